"""fitting: inverse problems of HDR imaging as differentiable least squares in JAX.

Response-curve recovery (Debevec & Malik 1997 and parametric models), SH
lighting fits, model selection and the command-line tools (``python -m fitting``).
Every solve runs in float64 inside ``jax.enable_x64(True)`` whatever the caller
chose, and every Optimistix/Lineax result code is checked.
"""

# --- response recovery (response.py and _response_*.py) ---------------------
# --- spherical harmonics (sh.py) --------------------------------------------
# --- lighting fits (lighting.py) --------------------------------------------
