"""Configuration: one schema, and frozen dataclass pytrees for the beam, patches, controller.

:data:`SCHEMA` is the single table of every configuration key - section, key, type,
unit, range, default, help - and drives TOML parsing, validation (the dataclasses check
their fields against the same rows), the defaults, ``jbeam config --show`` and the
README's key list (``jbeam config --keys``). Adding a key is one row; a ``[control]``
row whose key is a :class:`Control` field needs nothing else.

Physical numbers are array leaves (traceable, differentiable, vmappable); integers that
set array shapes (``n_elements``, ``n_modes``, ``N``) and model options are static
fields. Validation runs in ``__post_init__`` on concrete values only, so JAX can rebuild
these objects with tracers inside ``jit``/``vmap``/``grad``.

Patches are physical: centres in m from the clamp and a length in m
(``[patches] actuator_centres``, ``sensor_centres``, ``length``). Element numbers
(``[patches] actuators``, ``sensors``) are the paper's shorthand: they number the cells
of a *layout grid* of ``[patches] layout_elements`` equal cells (8, the paper's mesh, by
default), not the FE mesh, and are converted to metres once. ``[beam] n_elements`` is
a numerical choice only: refining the mesh never moves or shrinks a patch. The
geometry of a layout (overlaps, overhangs, the clamp) is checked in one place,
:func:`check_patch_layout`.

Units are SI throughout: m, Pa, kg/m^3, m/V, s.

The package, one concern per module (each imports only those above it in this list and
the base modules :mod:`jbeam.errors`, :mod:`jbeam.pytree`, :mod:`jbeam.config.plausibility`):

* :mod:`jbeam.config.schema` - the key table (:data:`SCHEMA`, :data:`DEFAULTS`,
  :class:`Key`, :func:`schema_markdown`);
* :mod:`jbeam.config.geometry` - the patch layout check (:func:`check_patch_layout`);
* :mod:`jbeam.config.build` - the frozen dataclasses, :class:`Config`;
* :mod:`jbeam.config.parse` - TOML reading and validation (:func:`load_config`,
  :func:`config_from_dict`, :func:`read_config_file`);
* :mod:`jbeam.config.show` - back to plain values and TOML (:func:`show_config`,
  :func:`config_to_dict`);
* :mod:`jbeam.config.defaults` - :func:`paper_config`, :func:`default_config`.

Every public name is re-exported here: ``from jbeam.config import X`` is the interface.
"""

from jbeam.config.build import (
    ROBUST_SPREADS,
    Beam,
    Config,
    Control,
    Layer,
    Material,
    Patches,
    PiezoMaterial,
    Robust,
    element_centres,
    layout_cells,
    shortest_decimals,
)
from jbeam.config.defaults import default_config, paper_config
from jbeam.config.geometry import check_patch_layout
from jbeam.config.parse import config_from_dict, load_config, read_config_file
from jbeam.config.schema import DEFAULTS, SCHEMA, Key, schema_markdown
from jbeam.config.show import config_poisson, config_to_dict, show_config

__all__ = [
    "Material",
    "PiezoMaterial",
    "Layer",
    "Beam",
    "Patches",
    "Control",
    "Robust",
    "ROBUST_SPREADS",
    "Config",
    "Key",
    "SCHEMA",
    "DEFAULTS",
    "paper_config",
    "default_config",
    "config_from_dict",
    "config_to_dict",
    "load_config",
    "read_config_file",
    "element_centres",
    "layout_cells",
    "shortest_decimals",
    "check_patch_layout",
    "schema_markdown",
    "show_config",
    "config_poisson",
]
