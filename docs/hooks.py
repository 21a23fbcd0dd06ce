"""MkDocs hook: publish the committed benchmark results (``benchmarks/results/``) as ``results/`` in the site."""

from __future__ import annotations

import pathlib
from typing import Any

from mkdocs.structure.files import File, Files

BENCHMARKS = pathlib.Path(__file__).resolve().parents[1] / "benchmarks"


def on_files(files: Files, config: Any) -> Files:
    """Add every file under ``benchmarks/results/`` so that the pages link to the tables and plots themselves."""
    for path in sorted((BENCHMARKS / "results").rglob("*")):
        if path.is_file() and "checkpoints" not in path.parts and path.suffix != ".log":  # a grid's local state
            relative = path.relative_to(BENCHMARKS).as_posix()
            files.append(File(relative, str(BENCHMARKS), config["site_dir"], config["use_directory_urls"]))
    return files
