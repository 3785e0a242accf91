"""Mirror augmentation of transitions and windows (one reflection on both paths, exact selection, seeds);
crops around moving pixels."""

import itertools

import pytest
import torch
from conftest import raycast_store
from torch.utils.data import DataLoader

from pcflow.data.augment import Mirror
from pcflow.data.datasets import TransitionDataset, WindowDataset

MIRROR = Mirror(world_normal=(1.0, 0.0, 0.0), action_signs=(-1.0, 1.0, 1.0))


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    return raycast_store(tmp_path_factory.mktemp("augment") / "store", episodes=2, steps=4,
                         split_fractions=(1.0, 0.0, 0.0))


def _fields(batch) -> dict:
    frames = {f"{name}.{part}": getattr(getattr(batch, name), part) for name in ("frame", "next_frame")
              for part in ("rgb", "depth", "T_world_camera")}
    return {**frames, **{name: getattr(batch, name) for name in
                         ("actions", "flow", "flow_valid", "past_actions", "previous_flow")}}


def _assert_equal(a, b, atol=0.0) -> None:
    fa, fb = _fields(a), _fields(b)
    for name in fa:
        assert torch.allclose(fa[name].double(), fb[name].double(), atol=atol), name
    assert a.frame.intrinsics == b.frame.intrinsics and a.next_frame.intrinsics == b.next_frame.intrinsics


def test_windows_and_transitions_mirror_alike_and_selection_is_exact(store):
    windows = WindowDataset(store, "train", length=3, stride=1, action_history=2, previous_flow=True)
    batch = windows.collate([windows[i] for i in range(len(windows))])
    assert MIRROR.action_signs == (-1.0, 1.0, 1.0) and batch.actions.shape[-1] == 3
    which = torch.arange(batch.batch_size) % 2 == 0
    for selection in (None, which):
        mirrored = MIRROR.windows(batch, selection)
        for t in range(batch.length):
            _assert_equal(mirrored.transition(t), MIRROR.transitions(batch.transition(t), selection), atol=1e-6)
    # where `which` is set the transition is the fully mirrored one, elsewhere the original
    step = batch.transition(1)
    picked, full = MIRROR.transitions(step, which), MIRROR.transitions(step)
    _assert_equal(picked[which.nonzero()[:, 0]], full[which.nonzero()[:, 0]])
    _assert_equal(picked[(~which).nonzero()[:, 0]], step[(~which).nonzero()[:, 0]])
    # by hand: columns reversed, flow x and the first action component negated
    assert torch.equal(full.frame.depth, step.frame.depth.flip(-1))
    assert torch.equal(full.flow[:, 0], -step.flow[:, 0].flip(-1)) and torch.equal(full.flow[:, 1:], step.flow[:, 1:].flip(-1))
    assert torch.equal(full.actions, step.actions * torch.tensor([-1.0, 1.0, 1.0]))
    assert torch.equal(full.past_actions[..., 0], -step.past_actions[..., 0])
    _assert_equal(MIRROR.transitions(full), step, atol=1e-6)  # twice: the original


def test_randomly_mirrors_reproducibly_and_differently_on_each_pass(store):
    train = TransitionDataset(store, "train")
    loader = DataLoader(train, batch_size=4, shuffle=False, collate_fn=train.collate)
    def signs(batches):  # +1 / -1 per transition: whether its first action component was negated
        return torch.cat([b.actions[:, 0] for b in batches]).sign()

    plain = signs(loader)
    first, again = MIRROR.randomly(loader, seed=3), MIRROR.randomly(loader, seed=3)
    passes = [signs(first) * plain, signs(first) * plain]
    assert torch.equal(passes[0], signs(again) * plain)      # same seed, same items mirrored
    assert not torch.equal(passes[0], passes[1])             # the next pass draws anew
    assert (passes[0] < 0).any() and (passes[0] > 0).any()
    assert (signs(MIRROR.randomly(loader, probability=1.0)) == -plain).all()
    assert (signs(MIRROR.randomly(loader, probability=0.0)) == plain).all()


def test_bad_mirrors_and_batches_are_refused(store):
    with pytest.raises(ValueError, match="action_signs"):
        Mirror((1.0, 0.0, 0.0), (-1.0, 0.5))
    with pytest.raises(ValueError, match="world_normal"):
        Mirror((0.0, 0.0, 0.0), (-1.0, 1.0))
    with pytest.raises(ValueError, match="probability"):
        MIRROR.randomly([], probability=1.5)
    train = TransitionDataset(store, "train")
    batch = train.collate([train[0], train[1]])
    with pytest.raises(ValueError, match="reflects 2-dimensional actions"):
        Mirror((1.0, 0.0, 0.0), (-1.0, 1.0)).transitions(batch)
    with pytest.raises(ValueError, match="bool tensor"):
        MIRROR.transitions(batch, torch.tensor([1, 0]))
    with pytest.raises(TypeError, match="TransitionBatch and WindowBatch"):
        list(MIRROR.randomly([torch.zeros(2, 3)]))


def test_moving_crops_centre_on_what_moves_and_end_whole(store):
    from pcflow.data.augment import MovingCrops

    train = TransitionDataset(store, "train", previous_flow=True)
    loader = DataLoader(train, batch_size=4, shuffle=False, collate_fn=train.collate)
    batch = next(iter(loader))
    moving = (batch.flow.norm(dim=1) > 1e-3) & batch.flow_valid[:, 0]
    assert moving.flatten(1).any(1).all()
    crops = MovingCrops(size=8, jitter=2, uniform_probability=0.0)
    generator = torch.Generator().manual_seed(0)
    for _ in range(5):
        left, top = crops.boxes(batch, generator)
        cropped = batch.crop(left, top, 8, 8)
        # a moving pixel within `jitter` of the centre lies in the box: each crop holds moving pixels
        assert (cropped.flow.norm(dim=1) > 1e-3).flatten(1).any(1).all()
        for i, (x, y) in enumerate(zip(left, top)):
            assert torch.equal(cropped.previous_flow[i], batch.previous_flow[i, :, y:y + 8, x:x + 8])
            assert torch.equal(cropped.next_frame.depth[i], batch.next_frame.depth[i, :, y:y + 8, x:x + 8])
    # the same seed, the same crops; the first `crop_batches` cropped over the passes, whole ones after
    sizes = [b.frame.width for b in MovingCrops(size=8).randomly(itertools.chain(loader, loader), crop_batches=3)]
    assert sizes[:3] == [8] * 3 and set(sizes[3:]) == {batch.frame.width} and len(sizes) > 3
    first, again = (list(MovingCrops(size=8).randomly(loader, seed=1)) for _ in range(2))
    assert all(torch.equal(a.flow, b.flow) for a, b in zip(first, again))
    with pytest.raises(ValueError, match="exceeds"):
        MovingCrops(size=batch.frame.width + 16).boxes(batch, generator)
    with pytest.raises(ValueError, match="uniform_probability"):
        MovingCrops(uniform_probability=2.0)
    with pytest.raises(TypeError, match="crops TransitionBatch"):
        list(MovingCrops(size=8).randomly([torch.zeros(2)]))
