"""The shipped models: each loads by name everywhere a model is taken, and scores what its card promises.

The check of each card collects a few fresh episodes (seeded apart from training; collection is
deterministic by seed) and scores the shipped model on them; it must land within
``pcflow.jobs.zoo.CHECK_TOLERANCE`` of the card.
"""

from __future__ import annotations

import importlib.util
import json

import pytest

from backbones import FlowBackbone, load_backbone
from pcflow.jobs.zoo import CHECK_TOLERANCE, check_failures, score_fresh_episodes, shipped_lines
from pcflow.models import WorldModel
from pcflow.training.checkpoints import load_model, model_folder
from pcflow.zoo import ZOO_DIR, resolve_model, shipped_card, shipped_models

SHIPPED = ("push64", "push64-stage1", "drawer64-stage1", "robosuite-push64-stage1")
#: the package's size budget for every shipped weights file together
SIZE_BUDGET_BYTES = 40_000_000


def test_the_zoo_ships_its_models_within_the_size_budget():
    assert set(SHIPPED) <= set(shipped_models())
    total = sum((folder / "model.safetensors").stat().st_size for folder in shipped_models().values())
    assert total <= SIZE_BUDGET_BYTES, f"{total / 1e6:.1f} MB of shipped weights"


@pytest.mark.parametrize("name", SHIPPED)
def test_a_shipped_model_loads_by_name_everywhere(name):
    card = shipped_card(name)
    folder = ZOO_DIR / name
    assert resolve_model(name) == folder and model_folder(name) == folder
    assert (folder / "README.md").read_text().startswith(f"# {name}\n")
    assert json.loads((folder / "config.json").read_text())["weights_sha256"]  # loading checks the bytes
    model = load_model(name)
    if card["kind"] == "stage1":
        assert isinstance(model, FlowBackbone) and isinstance(load_backbone(name), FlowBackbone)
    else:
        assert isinstance(model, WorldModel) and isinstance(WorldModel.from_pretrained(name), WorldModel)
    assert card["parameters"] == sum(p.numel() for p in model.parameters())
    assert any(line.startswith(f"{name}  {card['kind']}, {card['task']}: ") for line in shipped_lines())


def test_an_unknown_name_lists_the_shipped_models(tmp_path):
    with pytest.raises(FileNotFoundError,
                       match=r"no model folder at 'push65', nor a shipped model of that name \(shipped models: .*push64"):
        load_model("push65")
    (tmp_path / "push64").mkdir()
    assert resolve_model(tmp_path / "push64") == tmp_path / "push64"  # a folder that exists wins over a name


@pytest.mark.parametrize("name", SHIPPED)
def test_a_shipped_model_keeps_the_promise_of_its_card(name, tmp_path):
    check = shipped_card(name)["check"]
    if check["collect"]["task"].startswith("robosuite") and importlib.util.find_spec("robosuite") is None:
        pytest.skip("robosuite is not installed here (make test-mujoco3 runs this check)")
    assert check["tolerance"] == CHECK_TOLERANCE
    scored = score_fresh_episodes(name, check, tmp_path)
    assert not check_failures(check["metrics"], scored), check_failures(check["metrics"], scored)
