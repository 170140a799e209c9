"""fitting: inverse problems of HDR imaging as differentiable least squares in JAX.

Response-curve recovery (Debevec & Malik 1997 and parametric models), SH
lighting fits, model selection and the command-line tools (``python -m fitting``).
Every solve runs in float64 inside ``jax.enable_x64(True)`` whatever the caller
chose, and every Optimistix/Lineax result code is checked.
"""

# --- response recovery (response.py and _response_*.py) ---------------------
from .response import recover_response as recover_response, SolveError as SolveError
from .response import DEFAULT_SMOOTHNESS as DEFAULT_SMOOTHNESS
from ._debevec import debevec_curve as debevec_curve
from ._consistency import merge_bracket as merge_bracket, self_consistency as self_consistency
# --- learned response priors (_prior.py) -------------------------------------
from ._prior import ResponsePrior as ResponsePrior, learn_response_prior as learn_response_prior
from ._uncertainty import radiance_uncertainty as radiance_uncertainty
# --- spherical harmonics (sh.py) --------------------------------------------
from .sh import (
    clamped_cosine_coefficients as clamped_cosine_coefficients,
    eval_sh as eval_sh,
    fit_sh as fit_sh,
    irradiance_sh as irradiance_sh,
    project_sh as project_sh,
    sh_basis as sh_basis,
    window_sh as window_sh,
)
# --- lighting fits (lighting.py) --------------------------------------------
from .lighting import (
    DirectionalLight as DirectionalLight,
    InverseLighting as InverseLighting,
    LightingFit as LightingFit,
    brute_force_irradiance as brute_force_irradiance,
    extract_lights as extract_lights,
    fit_lighting as fit_lighting,
    inverse_lighting as inverse_lighting,
    inverse_lighting_jax as inverse_lighting_jax,
    irradiance_error as irradiance_error,
    load_lighting as load_lighting,
    normal_grid as normal_grid,
)
# --- the lighting prior and fits from part of the sphere (_lighting_prior.py) -
from ._lighting_prior import LightingPrior as LightingPrior, learn_lighting_prior as learn_lighting_prior
from ._lighting_prior import ProbeCompletion as ProbeCompletion, complete_probe as complete_probe
from ._lighting_prior import observation_masks as observation_masks
# --- compositing fits (_plane_albedo.py) ------------------------------------
from ._plane_albedo import fit_plane_albedo as fit_plane_albedo, PlaneAlbedoFit as PlaneAlbedoFit
from ._plane_albedo import PlaneFitError as PlaneFitError
# --- dataset-scale fits (batch.py: imported as a module) --------------------
from . import batch as batch
