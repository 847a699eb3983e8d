"""bicmp: Bi-CMPStereo (event-frame asymmetric stereo) from numpy.

The official model's forward pass and its Python preprocessing on bicmp's Rust core: event
files in any supported format, the event representations, the frame warp, the network on the
CPU or any GPU (WGSL through wgpu), metric depth and the DSEC metrics. numpy in, numpy out.

    import bicmp
    model = bicmp.Model("bicmp-weights.safetensors")            # backend="auto"
    disparity = model.infer("000002.png", "events.h5", 49599402840,
                            "cam_to_cam.yaml", "rectify_map.h5")   # (480, 640) float32

Computation releases the GIL; errors raise ValueError, OSError (FileNotFoundError, ...) or
RuntimeError with the one-line messages of the `bicmp` command line.
"""

from ._bicmp import (
    EVENT_DTYPE,
    Model,
    __version__,
    convert_checkpoint,
    depth,
    evaluate,
    read_events,
    represent,
    set_threads,
    warp_frame,
)

__all__ = [
    "EVENT_DTYPE",
    "Model",
    "__version__",
    "convert_checkpoint",
    "depth",
    "evaluate",
    "read_events",
    "represent",
    "set_threads",
    "warp_frame",
]
