"""render: the moderngl real-time IBL renderer lit by what ``fitting`` produced.

Headless and windowed contexts, meshes, cube maps, AO baking, shading, the HDR
post chain, differential-rendering composites, stills and the preview window
(``python -m render``).
"""
