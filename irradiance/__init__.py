"""irradiance: HDR data and its forward models.

Stacks of exposures and their metadata, response curves applied forwards and
backwards, merging into radiance maps, HDR file formats and GPU encodings,
light-probe mappings, photometry and a simulated camera. See DESIGN.md for the
layers: this package imports nothing from ``fitting`` or ``render``.
"""

from ._errors import InputError as InputError
from ._atomic import atomic_output as atomic_output, atomic_directory as atomic_directory
from ._data import sample_data as sample_data

# --- HDR files (hdrio.py) ---------------------------------------------------
from .hdrio import read_hdr as read_hdr, write_hdr as write_hdr
from .hdrio import read_exr_channels as read_exr_channels
# --- encodings (encodings.py: imported as a module) -------------------------
from . import encodings as encodings
# --- brackets (stack.py) ----------------------------------------------------
from .stack import Stack as Stack, ShotMetadata as ShotMetadata
from .loading import load_stack as load_stack
# --- response curves (response.py) ------------------------------------------
from .response import Response as Response, emor_basis as emor_basis
from .response import load_dorf as load_dorf, dorf_curves as dorf_curves
# --- merging (merge.py) -----------------------------------------------------
from .merge import merge as merge, merge_weights as merge_weights
# --- photometry (photometry.py) ---------------------------------------------
from .photometry import luminance as luminance, log_average_luminance as log_average_luminance
from .photometry import ev100 as ev100, reflected_meter_luminance as reflected_meter_luminance
from .photometry import calibrate_absolute as calibrate_absolute
# --- simulated camera (camera.py: imported as a module) ---------------------
from . import camera as camera
# --- light probes (probe.py: imported as a module) --------------------------
from . import probe as probe
