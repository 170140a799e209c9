"""render: the moderngl real-time IBL renderer lit by what ``fitting`` produced.

Headless and windowed contexts, meshes, cube maps, AO baking, shading, the HDR
post chain, differential-rendering composites, stills and the preview window
(``python -m render``).

Public API (see each module): contexts (``headless_context``, ``open_headless``,
``window_context``, ``RenderError``, ``StageTimer``), meshes and camera (``load_mesh``,
``sphere_mesh``, ``combine_meshes``, ``Mesh``, ``MeshPart``, ``vertex_tangents``, ``OrbitCamera``), materials (``Material``,
``MaterialTexture``, ``srgb_to_linear``), the probe on the GPU (``Environment``),
the scene (``Renderer``, ``Material``, ``Light``, ``RenderSettings``, ``Frame``,
``SceneObject``, ``GroundPlane``, ``read_texture``), the post chain (``PostChain``,
``PostSettings``) and AO baking (``bake_ao``, ``AOSettings``, ``AOBake``,
``sphere_directions``, ``plane_occlusion_sphere``).
"""

from .context import (
    RenderError as RenderError,
    headless_context as headless_context,
    open_headless as open_headless,
    window_context as window_context,
    StageTimer as StageTimer,
)
from .mesh import (Mesh as Mesh, MeshPart as MeshPart, load_mesh as load_mesh, sphere_mesh as sphere_mesh,
                   OrbitCamera as OrbitCamera, vertex_tangents as vertex_tangents, combine_meshes as combine_meshes)
from .material import MaterialTexture as MaterialTexture, srgb_to_linear as srgb_to_linear
from .environment import Environment as Environment, MAX_SH_ORDER as MAX_SH_ORDER
from .post import PostSettings as PostSettings, PostChain as PostChain
from .renderer import (
    Material as Material,
    Light as Light,
    RenderSettings as RenderSettings,
    Renderer as Renderer,
    Frame as Frame,
    SceneObject as SceneObject,
    GroundPlane as GroundPlane,
    read_texture as read_texture,
)
from .ao import (
    AOSettings as AOSettings,
    AOBake as AOBake,
    bake_ao as bake_ao,
    sphere_directions as sphere_directions,
    plane_occlusion_sphere as plane_occlusion_sphere,
)

# --- compositing (composite.py) ---------------------------------------------
from .composite import (
    CompositeScene as CompositeScene,
    CompositeResult as CompositeResult,
    Compositor as Compositor,
    ProbeView as ProbeView,
    differential_composite as differential_composite,
    load_plate as load_plate,
    plate_from_probe as plate_from_probe,
    view_camera as view_camera,
)
