"""Optional dependencies: one table, and a missing one is named with its install command."""

from __future__ import annotations

import re
import sys

import pytest

from pcflow._optional import OPTIONAL_PACKAGES, require


@pytest.mark.parametrize("name", sorted(OPTIONAL_PACKAGES))
def test_a_missing_package_says_what_needs_it_and_how_to_install_it(name, monkeypatch):
    monkeypatch.setitem(sys.modules, name, None)  # makes `import name` raise ImportError
    purpose, install = OPTIONAL_PACKAGES[name]
    with pytest.raises(ImportError) as error:
        require(name)
    assert purpose in str(error.value) and install in str(error.value) and name in str(error.value)


def test_the_lazy_imports_go_through_the_table(monkeypatch):
    """The store, the viewer, the diffusion stage and the sparse backbone all report through require()."""
    from backbones.minkunet import import_minkowski
    from pcflow.data.store import _zarr
    from pcflow.models.generator import _import_diffusers
    from viz.app import _viser

    for name, load in (("zarr", _zarr), ("viser", _viser), ("diffusers", _import_diffusers),
                       ("MinkowskiEngine", import_minkowski)):
        monkeypatch.setitem(sys.modules, name, None)
        with pytest.raises(ImportError, match=re.escape(OPTIONAL_PACKAGES[name][1])):
            load()
