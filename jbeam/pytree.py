"""Frozen dataclasses registered as JAX pytrees: the one decorator every data type uses.

Fields marked with :func:`static_field` are pytree metadata (they set array shapes or
choose algorithms and are part of jit cache keys); every other field is a leaf that can
be traced, differentiated and vmapped.
"""

from __future__ import annotations

import dataclasses

import jax

__all__ = ["pytree_dataclass", "static_field"]


def pytree_dataclass(cls):
    """``@dataclasses.dataclass(frozen=True)`` plus ``jax.tree_util.register_dataclass``."""
    return jax.tree_util.register_dataclass(dataclasses.dataclass(frozen=True)(cls))


def static_field(**kwargs):
    """A static (pytree-metadata) field: ``N: int = static_field(default=10)``."""
    return dataclasses.field(metadata=dict(static=True), **kwargs)
