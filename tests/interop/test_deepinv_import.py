"""lfdeconv.interop.deepinv says why deepinv cannot be imported, whatever the failure (runs without deepinv)."""
from __future__ import annotations

import importlib
import sys

import pytest


class _BrokenFinder:
    """A meta-path finder that makes ``import deepinv`` fail as a torchvision built for another torch does."""

    def find_spec(self, name, path=None, target=None):  # noqa: ANN001, ANN201
        if name == "deepinv":
            raise RuntimeError("operator torchvision::nms does not exist")
        return None


@pytest.mark.parametrize("broken", [True, False])
def test_a_failing_deepinv_import_is_an_import_error_naming_the_cause(monkeypatch, broken):
    monkeypatch.delitem(sys.modules, "lfdeconv.interop.deepinv", raising=False)
    monkeypatch.delitem(sys.modules, "deepinv", raising=False)
    if broken:
        monkeypatch.setattr(sys, "meta_path", [_BrokenFinder(), *sys.meta_path])
    else:
        monkeypatch.setitem(sys.modules, "deepinv", None)  # `import deepinv` raises ImportError
    with pytest.raises(ImportError) as info:
        importlib.import_module("lfdeconv.interop.deepinv")
    text = str(info.value)
    if broken:
        assert "installed but cannot be imported" in text and "torchvision::nms does not exist" in text
        assert "RuntimeError" in text and "torchvision" in text
    else:
        assert "pip install 'lfdeconv[deepinv]'" in text
