"""Checkers for notebook 06."""

from __future__ import annotations

from .core import run_check  # noqa: F401

__all__: list[str] = []
