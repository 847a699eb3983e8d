"""Typed stubs of bicmp's extension module (src/python/*.rs). `import bicmp` re-exports all of it."""

import os
import pathlib
from typing import Any, Literal, Mapping, Sequence, Union, final

import numpy as np
import numpy.typing as npt

__all__: list[str]
__version__: str

#: The structured dtype of `read_events`: packed records t int64 µs, x uint16, y uint16, p uint8.
EVENT_DTYPE: np.dtype[np.void]

_PathLike = Union[str, os.PathLike[str]]
_Backend = Literal["auto", "gpu", "cpu"]
_Precision = Literal["f32"]
#: A structured array with fields t, x, y, p (what `read_events` returns; faery's `on` is
#: read as p) or a dict of 1-D arrays t (integer µs), x, y (uint16 range), p (0/1, -1/+1 or
#: bool). Time-sorted.
_EventArrays = Union[npt.NDArray[np.void], Mapping[str, npt.ArrayLike]]
#: A DSEC `cam_to_cam.yaml`, or a dict shaped like it (`yaml.safe_load` of that file; numpy
#: arrays are accepted as matrices).
_Calibration = Union[_PathLike, Mapping[str, Any]]
#: An (H, W, 3) RGB frame, uint8 (or uint16 for a 16-bit frame), or the path of a PNG.
_FrameLike = Union[_PathLike, npt.NDArray[np.uint8], npt.NDArray[np.uint16]]

def read_events(
    path: _PathLike,
    t_start_us: int | None = None,
    t_end_us: int | None = None,
    *,
    time_unit: Literal["s", "ms", "us", "ns"] | None = None,
    geometry: tuple[int, int] | None = None,
) -> npt.NDArray[np.void]:
    """Events of any supported file (DSEC h5, Prophesee RAW/DAT, text/CSV, .npy, .npz) as a
    structured array of `EVENT_DTYPE`: `t` int64 µs in the file's time base (DSEC: absolute,
    t + t_offset), `x`, `y` uint16, `p` uint8 (1 = ON).

    With `t_start_us` and/or `t_end_us`, only events with t_start_us <= t < t_end_us: found
    through the file's index where it has one (DSEC ms_to_idx, binary searches on DAT/NumPy),
    in one streaming pass otherwise (RAW, text). A window needs a time-sorted file.
    `time_unit` and `geometry` (width, height) are the CLI's --time-unit and --geometry.

    Raises FileNotFoundError/OSError for a missing or unreadable file, ValueError for a file
    bicmp cannot read (the CLI's messages).
    """

def represent(
    events: _PathLike | _EventArrays,
    t_us: int,
    height: int = 480,
    width: int = 640,
    rectify_map: _PathLike | npt.NDArray[np.floating[Any]] | None = None,
    backend: _Backend = "cpu",
) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]:
    """The network's event representations for the sample at `t_us` (the events' time base):
    `(stack, voxel)`, float32 `(10, H, W)` (the mixed-density stack, level k = plane k) and
    `(5, H, W)` (the voxel grid), bit-identical to `bicmp events represent` and the official
    pipeline (its `[1,1,H,W,1,10]` stack is `stack.transpose(1, 2, 0)`).

    The newest 5,000,000 (stack) and 800,000 (voxel grid) events with t < t_us, rectified
    through `rectify_map` (a DSEC rectify_map.h5 or an (H, W, 2) array of (x_rect, y_rect)
    per raw pixel; without it the coordinates are used as they are) and masked to the frame.
    `events` is an event file (read through its index) or arrays (see `_EventArrays`).
    Problems of the data (an empty window, all voxel cells equal) are RuntimeWarnings.
    """

def warp_frame(
    frame: _FrameLike,
    calibration: _Calibration,
    backend: _Backend = "cpu",
) -> npt.NDArray[np.uint8] | npt.NDArray[np.uint16]:
    """The rectified left frame (camRect1) in the left event camera's view (camRect0), as
    the official `images/warp_left` cache and `bicmp frame warp`: OpenCV's nearest-neighbour
    warpPerspective with the calibration's rotation-only homography. Same dtype as `frame`.
    """

def depth(
    disparity: npt.ArrayLike,
    calibration: _Calibration,
    origin: tuple[int, int] = (0, 0),
) -> npt.NDArray[np.float32]:
    """Metric depth (the calibration's unit, DSEC: m) of an (H, W) disparity from
    `disparity_to_depth.cams_03` (Q): Z / W of Q [x y d 1]; NaN where d <= 0 or not finite.
    `origin` (x0, y0) is the sensor pixel of disparity[0, 0] (a window, e.g. infer's `size`).
    """

def evaluate(
    pred: _PathLike | npt.ArrayLike | Sequence[npt.ArrayLike],
    gt: _PathLike | npt.ArrayLike | Sequence[npt.ArrayLike],
) -> dict[str, Any]:
    """DSEC metrics (MAE, 1PE, 2PE, 3PE in %, RMSE) on the pixels whose ground truth is > 0,
    with the keys of `bicmp eval --json`: mean_over_images, mean_over_pixels (each {mae, 1pe,
    2pe, 3pe, rmse}), n_images, n_valid_pixels, sequences, per_image, skipped.

    Two folders: exactly `bicmp eval --pred PRED --gt GT --json` (DSEC layouts or flat folders
    of 16-bit PNGs). Two arrays ((H, W), (N, H, W) or lists of (H, W)): float arrays are
    disparity in px, uint16 arrays the DSEC PNG encoding (disparity * 256, 0 = invalid);
    per_image entries carry the image's `index` (no file names).
    """

def set_threads(n: int) -> None:
    """The CPU threads of every computation in this process (the CLI's `--threads`; default:
    one per core). Call it before the first computation: the thread pool is built once, and
    a later call with another count raises ValueError, as does 0 or more than 1024.
    """

def convert_checkpoint(
    checkpoint: _PathLike,
    output: _PathLike,
    *,
    only_used: bool = False,
    f32: bool = False,
    entry: str | None = None,
    force: bool = False,
) -> pathlib.Path:
    """`bicmp weights convert`: the official final.pth (PyTorch zip checkpoint, read without
    torch and without executing its pickle) to a safetensors file for `Model`, checked
    against the model's 655 keys (nothing is written if the model could not run from it,
    unless `force`). Prints the CLI's summary to stdout; returns `output` as a pathlib.Path.
    """

@final
class Model:
    """The Bi-CMPStereo network with its weights on one backend. It is compiled once per input
    size and reused; any H and W of at least 32 run (other sizes than multiples of 16 are
    padded at the bottom and right and the output cropped back, as in `bicmp infer`).

    `backend`: "auto" (a hardware GPU when there is one, else the CPU backend), "gpu" (the
    WGSL kernels; lavapipe without a GPU) or "cpu". `precision`: "f32" (f16 is not available
    in this build). Calls run one at a time per Model (other threads wait, without the GIL).
    """

    def __new__(
        cls,
        weights: _PathLike,
        backend: _Backend = "auto",
        precision: _Precision = "f32",
    ) -> "Model":
        """Load a safetensors weights file (`convert_checkpoint` makes one from final.pth);
        weights that do not fit the model raise ValueError listing the problems."""

    @staticmethod
    def seeded(backend: _Backend = "auto", precision: _Precision = "f32") -> "Model":
        """bicmp's deterministic test weights (the golden tests'): every step runs for
        real, but the disparity means nothing."""

    @property
    def backend(self) -> Literal["cpu", "gpu"]:
        """What runs the network (what "auto" chose)."""

    @property
    def device(self) -> str:
        """The device, e.g. "cpu (2 threads)" or "gpu: <adapter name>"."""

    @property
    def precision(self) -> _Precision: ...

    @property
    def weights(self) -> str:
        """Where the weights came from (the file, or "seeded")."""

    @property
    def compilations(self) -> int:
        """How many times the disparity network was built and compiled (once per size)."""

    def __call__(
        self,
        image: npt.ArrayLike,
        stack: npt.ArrayLike,
        voxel: npt.ArrayLike,
    ) -> npt.NDArray[np.float32]:
        """The network on its own tensors, float32 (float16/64 are converted): `image`
        (1, 3, H, W) or (3, H, W) (BGR, 2*u/255 - 1), `stack` (1, 1, H, W, 1, 10) (the
        official layout), (1, 10, H, W) or (10, H, W) (as `represent` returns it), `voxel`
        (1, 5, H, W) or (5, H, W). A reference dump passes as it is. Returns the disparity,
        (H, W) float32, px."""

    def run_tensors(
        self,
        image: npt.ArrayLike,
        stack: npt.ArrayLike,
        voxel: npt.ArrayLike,
        dump: bool = False,
    ) -> dict[str, npt.NDArray[np.float32]]:
        """What `bicmp run-tensors` writes: `output.disparity` (1, 1, H, W), the 12 iteration
        predictions `iter.pred.00` .. `iter.pred.11`, and with `dump` every stage tensor under
        the names of the official reference dump (compare with a PyTorch run layer by layer).
        """

    def infer(
        self,
        frame: _FrameLike,
        events: _PathLike | _EventArrays,
        t_us: int,
        calibration: _Calibration,
        rectify_map: _PathLike | npt.NDArray[np.floating[Any]] | None = None,
        *,
        frame_warped: bool = False,
        size: tuple[int, int] | None = None,
    ) -> npt.NDArray[np.float32]:
        """The whole pipeline, as `bicmp infer`: the rectified left frame (camRect1; with
        `frame_warped` already in the event camera's view, e.g. DSEC's images/warp_left) is
        warped into the left event camera, the events before `t_us` (the events' time base;
        DSEC: absolute µs as in the sequence csv) become the stack and the voxel grid, and the
        network runs. Returns the disparity of the event camera, (H, W) float32 px, or of its
        centred `size` = (width, height) window.

        Checks everything before the network runs (calibration, events and the time inside
        the recording, frame size, rectify map). Ctrl-C interrupts between the stages (read +
        represent + warp, then the network).
        """
