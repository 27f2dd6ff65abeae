"""jbeam: differentiable periodic-output-feedback control design for smart beams.

The data flow, one module per stage::

    config -> laminate -> element -> assembly -> modal -> statespace -> discretise
           -> injection (G) -> pof (K) -> simulate -> objective -> optimize / sweep

jbeam computes in float64 and never changes JAX's global configuration on import:
call ``jax.config.update("jax_enable_x64", True)`` first (the CLI does).
"""

from importlib.metadata import PackageNotFoundError, version

from jbeam.compilation_cache import warn_if_deadlocking_jaxlib
from jbeam.config import (
    Beam,
    Config,
    Control,
    Layer,
    Material,
    Patches,
    PiezoMaterial,
    config_from_dict,
    load_config,
    paper_config,
)
from jbeam.control.discretise import SampledSystems, sampled_systems, zoh
from jbeam.control.pof_design import PofDesign, design_pof
from jbeam.control.simulate import Trajectory, response_metrics, simulate_injection, simulate_pof
from jbeam.design.objective import DesignParams, LossWeights, design_loss
from jbeam.errors import (
    ConfigError,
    DesignInfeasibleError,
    JBeamError,
    ModelError,
    NearDegenerateModesError,
    NonFiniteError,
    PoleError,
    SamplingError,
)
from jbeam.model.assembly import Assembly, assemble, patch_coverage
from jbeam.model.element import element_matrices, shear_strain_operator
from jbeam.model.laminate import Laminate, laminate_coefficients, sandwich_laminate
from jbeam.model.modal import ModalModel, generalised_eigh, modal_model
from jbeam.model.statespace import StateSpace, build_model, build_state_space, state_space

warn_if_deadlocking_jaxlib()

try:
    __version__ = version("jbeam")
except PackageNotFoundError:  # pragma: no cover - source tree without install
    __version__ = "0.0.0"
