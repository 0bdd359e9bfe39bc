"""MkDocs hook: write the generated reference pages into the site at build time.

``reference/config.md`` comes from :func:`lfdeconv.config.reference.config_reference` (the
RunConfig dataclasses), ``reference/train-config.md`` from
:func:`~lfdeconv.config.reference.train_config_reference` (the TrainConfig dataclasses), ``reference/optics.md`` from
:func:`lfdeconv.simulate.reference.optics_reference` (OpticsParams and the shipped optics files) and
``reference/cli.md`` from :func:`lfdeconv.cli.reference.cli_reference`
(the argument parser), so the pages always match the installed code. Nothing is written into
``docs/``: the pages exist only in the build.
"""
from __future__ import annotations

from mkdocs.structure.files import File, Files

GENERATED = {
    "reference/config.md": ("lfdeconv.config.reference", "config_reference"),
    "reference/train-config.md": ("lfdeconv.config.reference", "train_config_reference"),
    "reference/optics.md": ("lfdeconv.simulate.reference", "optics_reference"),
    "reference/cli.md": ("lfdeconv.cli.reference", "cli_reference"),
}


def on_files(files: Files, config) -> Files:
    import importlib

    for uri, (module, name) in GENERATED.items():
        content = getattr(importlib.import_module(module), name)()
        existing = files.get_file_from_path(uri)
        if existing is not None:
            files.remove(existing)
        files.append(File.generated(config, uri, content=content))
    return files
