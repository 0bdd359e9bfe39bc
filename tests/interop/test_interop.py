"""Interop adapters without their optional libraries: a clear message says what to install."""
from __future__ import annotations

import importlib
import importlib.util
import sys

import pytest


@pytest.mark.skipif(importlib.util.find_spec("deepinv") is not None, reason="deepinv is installed")
def test_deepinv_adapter_without_deepinv_says_what_to_install(monkeypatch):
    monkeypatch.delitem(sys.modules, "lfdeconv.interop.deepinv", raising=False)
    with pytest.raises(ImportError, match=r"pip install 'lfdeconv\[deepinv\]'"):
        importlib.import_module("lfdeconv.interop.deepinv")


def test_the_interop_package_imports_no_optional_library():
    """In a fresh interpreter, importing lfdeconv and lfdeconv.interop loads no optional library."""
    import subprocess

    code = ("import sys, lfdeconv, lfdeconv.interop; "
            "print(','.join(m for m in ('deepinv', 'torchvision') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""
