"""fitting: inverse problems of HDR imaging as differentiable least squares in JAX.

Response-curve recovery (Debevec & Malik 1997 and parametric models), SH
lighting fits, model selection and the command-line tools (``python -m fitting``).
Every solve runs in float64 inside ``jax.enable_x64(True)`` whatever the caller
chose, and every Optimistix/Lineax result code is checked.
"""

import importlib
import importlib.util

#: Every public name and the submodule that defines it. The submodules are imported on first use
#: (PEP 562): ``import fitting.batch`` in a batch's parent process, or ``python -m fitting --help``,
#: then starts without importing JAX (1.8 s here), which only the fits need.
_EXPORTS = {
    # --- response recovery (response.py and _response_*.py) ---------------------
    "recover_response": ".response",
    "SolveError": ".response",
    "DEFAULT_SMOOTHNESS": ".response",
    "debevec_curve": "._debevec",
    "merge_bracket": "._consistency",
    "self_consistency": "._consistency",
    # --- learned response priors (_prior.py) -------------------------------------
    "ResponsePrior": "._prior",
    "learn_response_prior": "._prior",
    "radiance_uncertainty": "._uncertainty",
    # --- spherical harmonics (sh.py) --------------------------------------------
    "clamped_cosine_coefficients": ".sh",
    "eval_sh": ".sh",
    "eval_sh_latlong": ".sh",
    "fit_sh": ".sh",
    "irradiance_sh": ".sh",
    "project_sh": ".sh",
    "sh_basis": ".sh",
    "window_sh": ".sh",
    # --- lighting fits (lighting.py) --------------------------------------------
    "DirectionalLight": ".lighting",
    "InverseLighting": ".lighting",
    "LightingFit": ".lighting",
    "brute_force_irradiance": ".lighting",
    "extract_lights": ".lighting",
    "fit_lighting": ".lighting",
    "inverse_lighting": ".lighting",
    "inverse_lighting_jax": ".lighting",
    "irradiance_error": ".lighting",
    "load_lighting": ".lighting",
    "normal_grid": ".lighting",
    # --- the lighting prior and fits from part of the sphere (_lighting_prior.py) -
    "LightingPrior": "._lighting_prior",
    "learn_lighting_prior": "._lighting_prior",
    "ProbeCompletion": "._lighting_prior",
    "complete_probe": "._lighting_prior",
    "observation_masks": "._lighting_prior",
    # --- compositing fits (_plane_albedo.py) ------------------------------------
    "fit_plane_albedo": "._plane_albedo",
    "PlaneAlbedoFit": "._plane_albedo",
    "PlaneFitError": "._plane_albedo",
    # --- dataset-scale fits (batch.py: imported as a module) --------------------
    "batch": ".batch",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        if importlib.util.find_spec(f"{__name__}.{name}") is None:
            raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
        module = "." + name  # a submodule, as ``fitting.lighting`` was once the package imported it all
    value = importlib.import_module(module, __name__)
    if module.lstrip(".") != name:  # a name defined in the module, not the module itself
        value = getattr(value, name)
    globals()[name] = value  # later lookups skip this function
    return value


def __dir__():
    return sorted(set(globals()) | set(_EXPORTS))
