"""The Python package `bicmp` (src/python/) on the fixtures: every function, equality with the
`bicmp` command line's outputs, the network on case 2's reference tensors within the Rust
golden tests' bounds, bad input, and the behaviour Python users rely on (the GIL is released,
arrays are read in place or converted, Ctrl-C between stages, typed stubs).

Run by .ci/run after `pip install --no-build-isolation .` into the CI venv:
`python -m pytest tests/python`. BICMP_BIN overrides the CLI binary's path.
"""
import io
import json
import os
import pathlib
import re
import signal
import subprocess
import sys
import textwrap
import threading
import time
import tracemalloc

import h5py
import hdf5plugin  # noqa: F401  (registers the Blosc filter of the DSEC fixtures)
import numpy as np
import OpenEXR
import pytest
import safetensors.numpy
import yaml
import zstandard

import bicmp

ROOT = pathlib.Path(__file__).resolve().parents[2]
BIN = pathlib.Path(os.environ.get("BICMP_BIN", ROOT / "target" / "release" / "bicmp"))
DATA = ROOT / "tests" / "data"
SEQ = DATA / "dsec-mini" / "test" / "synth_00_a"
EVENTS = SEQ / "events" / "right" / "events.h5"
RMAP = SEQ / "events" / "right" / "rectify_map.h5"
CALIB = SEQ / "calibration" / "cam_to_cam.yaml"
FRAME = SEQ / "images" / "left" / "rectified" / "000002.png"
WARPED = SEQ / "images" / "warp_left" / "000002.png"
T_US = 49599402840  # the first row of the sequence csv (file index 2)


def cli(*args, ok=True):
    r = subprocess.run([str(BIN), *map(str, args)], capture_output=True, text=True)
    if ok:
        assert r.returncode == 0, r.stderr
    return r


def cli_error(*args):
    """The CLI's one-line message for a failing command (without `error: `)."""
    r = cli(*args, ok=False)
    assert r.returncode == 1
    line = r.stderr.strip().splitlines()[-1]
    assert line.startswith("error: "), r.stderr
    return line[len("error: "):]


def load_tensors(path):
    """A safetensors file (or .safetensors.zst), read without bicmp."""
    raw = pathlib.Path(path).read_bytes()
    if str(path).endswith(".zst"):
        raw = zstandard.ZstdDecompressor().stream_reader(io.BytesIO(raw)).read()
    return safetensors.numpy.load(raw)


def read_exr(path):
    with OpenEXR.File(str(path)) as f:
        return np.array(f.channels()["Y"].pixels)


def read_png(path):
    import cv2

    return cv2.imread(str(path), cv2.IMREAD_UNCHANGED)


def rgb(path):
    return read_png(path)[..., ::-1]


def rel_l2(got, want):
    got, want = got.astype(np.float64), want.astype(np.float64)
    den = np.sqrt((want**2).sum())
    num = np.sqrt(((got - want) ** 2).sum())
    return num / den if den > 0 else num


@pytest.fixture(scope="module")
def model():
    return bicmp.Model.seeded(backend="cpu")


@pytest.fixture(scope="module")
def seeded_file(tmp_path_factory):
    """bicmp's seeded weights as a file, for the CLI (183 MiB; removed afterwards)."""
    p = tmp_path_factory.mktemp("weights") / "seeded.safetensors"
    cli("weights", "seeded", "--out", p, "--only-used")
    yield p
    p.unlink()


@pytest.fixture(scope="module")
def case2():
    return load_tensors(DATA / "golden" / "case2.safetensors.zst")


def gpu_or_skip(fn):
    """Run `fn`; skip when no Vulkan adapter exists (CI installs lavapipe, so it runs there)."""
    try:
        return fn()
    except RuntimeError as e:
        if "no usable GPU adapter" in str(e):
            pytest.skip(str(e))
        raise


# ---------------------------------------------------------------------------------------
# read_events
# ---------------------------------------------------------------------------------------

FORMATS = sorted((DATA / "formats").iterdir()) + [
    DATA / "conventions" / "faery.csv",
    DATA / "conventions" / "faery.npy",
    DATA / "conventions" / "metavision_eventcd.npy",
    DATA / "filters" / "blosc2_default.h5",
]


def test_read_events_dsec_matches_h5py():
    ev = bicmp.read_events(EVENTS)
    assert ev.dtype == bicmp.EVENT_DTYPE
    assert ev.dtype.names == ("t", "x", "y", "p") and ev.dtype.itemsize == 13
    with h5py.File(EVENTS, "r") as f:
        t = f["events/t"][:].astype("<i8") + int(f["t_offset"][()])
        assert np.array_equal(ev["t"], t)
        assert np.array_equal(ev["x"], f["events/x"][:]) and np.array_equal(ev["y"], f["events/y"][:])
        assert np.array_equal(ev["p"], f["events/p"][:])


@pytest.mark.parametrize("path", FORMATS, ids=lambda p: p.name)
def test_read_events_every_format_equals_cli_convert(path, tmp_path):
    ev = bicmp.read_events(path)
    out = tmp_path / "o.npz"
    cli("events", "convert", path, out)
    with np.load(out) as z:
        for k in "txyp":
            assert np.array_equal(ev[k], z[k]), k
    assert len(ev) > 0


@pytest.mark.parametrize(
    "path",
    [EVENTS, DATA / "formats" / "synth_00_a_first20k.dat", DATA / "formats" / "synth_00_a_first20k_cd.npy",
     DATA / "formats" / "synth_00_a_first20k.evt3.raw", DATA / "formats" / "synth_00_a_first20k.txt"],
    ids=lambda p: p.name,
)
def test_read_events_windows(path):
    # Indexed formats (h5, dat, npy) and streamed ones (raw, txt) give the same windows.
    ev = bicmp.read_events(path)
    t = ev["t"]
    a, b = int(t[len(t) // 3]), int(t[2 * len(t) // 3]) + 1
    for lo, hi in [(a, b), (a, None), (None, b), (a, a), (int(t[0]) - 5, int(t[0])), (int(t[-1]) + 1, None)]:
        want = ev[((t >= lo) if lo is not None else True) & ((t < hi) if hi is not None else True)]
        got = bicmp.read_events(path, lo, hi)
        assert np.array_equal(got, want), (lo, hi)
    with pytest.raises(ValueError, match="is after t_end_us"):
        bicmp.read_events(path, b, a)


def test_read_events_options():
    # --time-unit: a header-less CSV in ns.
    ns = bicmp.read_events(DATA / "conventions" / "noheader_ns.csv", time_unit="ns")
    assert len(ns) > 0 and ns["t"].dtype == np.int64
    with pytest.raises(ValueError, match="time_unit"):
        bicmp.read_events(EVENTS, time_unit="fortnights")


# ---------------------------------------------------------------------------------------
# represent
# ---------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def cli_repr(tmp_path_factory):
    out = tmp_path_factory.mktemp("repr") / "r.safetensors"
    cli("events", "represent", "--events", EVENTS, "--rectify-map", RMAP, "--t-us", T_US, "--out", out, "--backend", "cpu")
    t = load_tensors(out)
    stack = t["output.event_stack"]
    assert stack.shape == (1, 1, 480, 640, 1, 10)
    return stack[0, 0, :, :, 0, :].transpose(2, 0, 1), t["output.event_voxel"][0]


def test_represent_equals_cli_from_a_file_an_array_and_a_dict(cli_repr):
    want_s, want_v = cli_repr
    ev = bicmp.read_events(EVENTS)
    with h5py.File(RMAP, "r") as f:
        rmap = f["rectify_map"][:]
    for events, m in [(EVENTS, RMAP), (str(EVENTS), str(RMAP)), (ev, rmap),
                      ({k: ev[k] for k in "txyp"}, rmap.astype(np.float64))]:
        s, v = bicmp.represent(events, T_US, rectify_map=m)
        assert s.shape == (10, 480, 640) and v.shape == (5, 480, 640)
        assert s.dtype == np.float32 and v.dtype == np.float32
        # Bit-identical (NaN-free: compare the bits).
        assert np.array_equal(s.view(np.uint32), want_s.view(np.uint32))
        assert np.array_equal(v.view(np.uint32), want_v.view(np.uint32))


def test_represent_other_sizes_without_a_map_equal_cli(tmp_path):
    src = DATA / "formats" / "synth_00_a_first20k.npz"
    ev = bicmp.read_events(src)
    t = int(ev["t"][-1]) - 1000
    out = tmp_path / "r.safetensors"
    cli("events", "represent", "--events", src, "--t-us", t, "--height", 100, "--width", 150, "--out", out, "--backend", "cpu")
    want = load_tensors(out)
    with pytest.warns(RuntimeWarning, match="outside the 150x100 frame"):
        s, v = bicmp.represent(ev, t, height=100, width=150)
    assert np.array_equal(s, want["output.event_stack"][0, 0, :, :, 0, :].transpose(2, 0, 1))
    assert np.array_equal(v, want["output.event_voxel"][0])


def test_represent_reproduces_the_official_digests_of_case1():
    # Reference case 1: the official pipeline's stack and voxel grid (5.29M events), given as
    # sha256 of their float32 bytes, with the rectify map of the reference formula.
    import hashlib

    exp = json.loads((DATA / "case1" / "expected.json").read_text())
    y, x = np.mgrid[0:480, 0:640].astype(np.float64)
    xr = x + 1.5 + 0.01 * (x - 320.0) + 2.0 * np.sin(2.0 * np.pi * y / 480.0)
    yr = y - 1.2 + 0.008 * (y - 240.0) + 1.5 * np.cos(2.0 * np.pi * x / 640.0)
    rmap = np.stack([xr, yr], axis=-1).astype(np.float32)
    assert hashlib.sha256(rmap.tobytes()).hexdigest() == exp["rectify_map_sha256"]
    s, v = bicmp.represent(DATA / "case1" / "events.h5", exp["t_end"], rectify_map=rmap)
    official_stack = np.ascontiguousarray(s.transpose(1, 2, 0))  # [H, W, 10] = [1,1,H,W,1,10]
    assert hashlib.sha256(official_stack.tobytes()).hexdigest() == exp["event_stack_sha256"]
    assert hashlib.sha256(v.tobytes()).hexdigest() == exp["event_voxel_sha256"]


def test_represent_gpu_is_bit_identical_to_cpu(cli_repr):
    s, v = gpu_or_skip(lambda: bicmp.represent(EVENTS, T_US, rectify_map=RMAP, backend="gpu"))
    assert np.array_equal(s, cli_repr[0]) and np.array_equal(v, cli_repr[1])


def test_represent_empty_window_warns():
    with pytest.warns(RuntimeWarning, match="no events before"):
        s, v = bicmp.represent(EVENTS, 1000, rectify_map=RMAP)
    assert not s.any() and not v.any()


# ---------------------------------------------------------------------------------------
# warp_frame, depth
# ---------------------------------------------------------------------------------------


def test_warp_frame_equals_dsec_warp_left_and_cli(tmp_path):
    want = rgb(WARPED)
    frame = rgb(FRAME)  # a strided view (BGR -> RGB): converted, not refused
    assert not frame.flags.c_contiguous
    for f in [frame, np.ascontiguousarray(frame), FRAME]:
        got = bicmp.warp_frame(f, CALIB)
        assert got.dtype == np.uint8 and got.shape == (480, 640, 3)
        assert np.array_equal(got, want)
    out = tmp_path / "w.png"
    cli("frame", "warp", "--frame", FRAME, "--calib", CALIB, "--out", out, "--backend", "cpu")
    assert np.array_equal(rgb(out), want)
    # 16-bit frames keep their depth.
    f16 = frame.astype(np.uint16) * 257
    assert np.array_equal(bicmp.warp_frame(f16, CALIB), want.astype(np.uint16) * 257)
    gpu = gpu_or_skip(lambda: bicmp.warp_frame(frame, CALIB, backend="gpu"))
    assert np.array_equal(gpu, want)


def calibration_dict():
    """cam_to_cam.yaml of the fixture as the dict users have: yaml.safe_load of the file."""
    return yaml.safe_load(CALIB.read_text())


def test_calibration_dict_gives_the_same_results_as_the_file():
    cal = calibration_dict()
    assert cal["intrinsics"]["camRect0"]["resolution"] == [640, 480]
    want = bicmp.warp_frame(FRAME, CALIB)
    assert np.array_equal(bicmp.warp_frame(FRAME, cal), want)
    # numpy arrays as matrices, tuples as lists.
    cal["extrinsics"]["R_rect0"] = np.array(cal["extrinsics"]["R_rect0"])
    cal["intrinsics"]["camRect0"]["camera_matrix"] = tuple(cal["intrinsics"]["camRect0"]["camera_matrix"])
    assert np.array_equal(bicmp.warp_frame(FRAME, cal), want)
    d = np.linspace(-1, 50, 480 * 640, dtype=np.float32).reshape(480, 640)
    assert np.array_equal(bicmp.depth(d, cal), bicmp.depth(d, CALIB), equal_nan=True)


def test_depth_follows_q():
    d = np.array([[10.0, 0.0, -1.0, np.nan], [560.0 / 3, 1e-30, 2.0, 3.0]], np.float32)
    z = bicmp.depth(d, CALIB)
    assert z.dtype == np.float32 and z.shape == d.shape
    # DSEC Q: depth = f * baseline / d = 560 * 0.6 / d.
    assert np.isclose(z[0, 0], 33.6) and np.isclose(z[1, 0], 1.8) and np.isclose(z[1, 2], 168.0)
    assert np.isnan(z[0, 1:]).all()


# ---------------------------------------------------------------------------------------
# Model on tensors: case 2 and run-tensors
# ---------------------------------------------------------------------------------------

# The Rust golden tests' bounds (tests/it/golden_model.rs, README "Exactness"), from the official
# code's float32-vs-float64 drift.
def bounds(name, max_ref):
    if name == "output.disparity":
        return 5e-6, 5e-4
    if name.startswith("iter.pred.") or name.endswith(".up4"):
        return 1e-5, 1e-3
    return 2e-5, 5e-5 * max(max_ref, 1.0)


def check(name, got, want):
    want = want.astype(np.float32)
    assert got.shape == want.shape, name
    assert np.isfinite(got).all(), name
    rl, ma = bounds(name, float(np.abs(want).max()))
    err = float(np.abs(got.astype(np.float64) - want).max())
    assert rel_l2(got, want) <= rl and err <= ma, f"{name}: rel_l2 {rel_l2(got, want):.2e}, max_abs {err:.2e}"


def test_model_on_case2_within_the_golden_bounds(model, case2):
    img, st, vx = case2["input.image"], case2["input.event_stack"], case2["input.event_voxel"]
    want = case2["output.disparity"][0, 0]
    assert st.dtype == np.int8  # the dump stores the stack (-1/0/+1) as int8
    d = model(img, st, vx)  # the official shapes and dtypes, as in the dump
    assert d.shape == (80, 144) and d.dtype == np.float32
    check("output.disparity", d, want)
    # The other accepted layouts and dtypes give the same disparity, bit for bit: the float32
    # stack, and the tensors without the leading ones ([3,H,W], [10,H,W], [5,H,W]; [1,10,H,W]).
    # On a 32x48 crop: the network at 80x144 costs seconds per call on the CPU backend.
    img, st, vx = img[..., :32, :48], st[:, :, :32, :48], vx[..., :32, :48]
    d = model(img, st, vx)
    assert d.shape == (32, 48)
    planes = st[0, 0, :, :, 0, :].transpose(2, 0, 1)
    for args in [(img, st.astype(np.float32), vx), (img[0], planes, vx[0]), (img, planes[None], vx)]:
        assert np.array_equal(model(*args), d)


def test_model_every_stage_tensor_of_case2(model, case2):
    got = model.run_tensors(case2["input.image"], case2["input.event_stack"], case2["input.event_voxel"], dump=True)
    checked = 0
    for name, want in case2.items():
        # As tests/it/golden_model.rs: the hourglasses fuse conv5 with its residual and relu,
        # so the graph never holds vol4.hg*.conv5 (tests/it/golden_vol3d.rs checks the layer).
        if name.startswith("input.") or name == "stage.fnet_V.fmap16_unused" or name in ("vol4.hg1.conv5", "vol4.hg2.conv5"):
            continue
        assert name in got, f"{name} not produced"
        check(name, got[name], want)
        checked += 1
    assert checked >= 100
    assert [k for k in got if k.startswith("iter.pred.")] == [f"iter.pred.{k:02}" for k in range(12)]


def test_run_tensors_equals_cli(model, case2, seeded_file, tmp_path):
    out = tmp_path / "out.safetensors"
    cli("run-tensors", "--weights", seeded_file, "--input", DATA / "golden" / "case2.safetensors.zst",
        "--output", out, "--backend", "cpu")
    want = load_tensors(out)
    got = model.run_tensors(case2["input.image"], case2["input.event_stack"], case2["input.event_voxel"])
    assert sorted(got) == sorted(want)
    for k in want:
        assert np.array_equal(got[k], want[k]), k
    # The disparity network (without predictions) gives the same disparity, bit for bit.
    d = model(case2["input.image"], case2["input.event_stack"], case2["input.event_voxel"])
    assert np.array_equal(d, want["output.disparity"][0, 0])
    # Model from the weights file = Model.seeded().
    m2 = bicmp.Model(seeded_file, backend="cpu")
    assert m2.weights == str(seeded_file) and m2.backend == "cpu" and m2.precision == "f32"
    crop = (case2["input.image"][..., :32, :48], case2["input.event_stack"][:, :, :32, :48],
            case2["input.event_voxel"][..., :32, :48])
    assert np.array_equal(m2(*crop), model(*crop))


def test_model_is_compiled_once_per_size(case2):
    m = bicmp.Model.seeded(backend="cpu")
    assert m.compilations == 0

    def crop(h, w):
        return case2["input.image"][..., :h, :w], case2["input.event_stack"][:, :, :h, :w], case2["input.event_voxel"][..., :h, :w]

    d = m(*crop(32, 48))
    assert m.compilations == 1
    assert np.array_equal(m(*crop(32, 48)), d) and m.compilations == 1
    # Another size, padded: 32x35 runs at 32x48, which is compiled already.
    small = m(*crop(32, 35))
    assert small.shape == (32, 35) and m.compilations == 1
    sub = m(*crop(32, 32))
    assert sub.shape == (32, 32) and m.compilations == 2
    assert np.array_equal(m(*crop(32, 48)), d) and m.compilations == 2  # both sizes kept
    m(*crop(48, 48))  # a third size: the least recently used one (32x32) is dropped
    assert m.compilations == 3
    assert np.array_equal(m(*crop(32, 48)), d) and m.compilations == 3
    assert np.array_equal(m(*crop(32, 32)), sub) and m.compilations == 4


def test_model_gpu_equals_cpu_on_a_crop_of_case2(model, case2):
    # The WGSL network through the module. tests/it/golden_model.rs holds both backends to case
    # 2's reference on the whole 80x144; on lavapipe that costs 80 s, so here a 32x32 crop
    # (15 s there) is held to the CPU backend within the final disparity's golden bounds.
    m = gpu_or_skip(lambda: bicmp.Model.seeded(backend="gpu"))
    assert m.backend == "gpu" and m.device.startswith("gpu: ")
    crop = (case2["input.image"][..., :32, :32], case2["input.event_stack"][:, :, :32, :32],
            case2["input.event_voxel"][..., :32, :32])
    check("output.disparity", m(*crop), model(*crop))


def shared(rel):
    """A file of the project's shared/ folder ($BICMP_SHARED, beside the clone, or
    /work/shared), as the Rust tests find it (tests/common/mod.rs); None when absent."""
    roots = [os.environ.get("BICMP_SHARED"), ROOT.parent / "shared", ROOT.parents[1] / "shared", "/work/shared"]
    for r in roots:
        if r and (pathlib.Path(r) / rel).exists():
            return pathlib.Path(r) / rel
    return None


def test_model_on_the_shared_reference_file_as_it_is(model):
    # The reference dump itself (float32 stack, as the official code wrote it), not the
    # repository's int8 copy: the disparity and the 12 predictions within the golden bounds.
    p = shared("reference/case2_small.safetensors")
    if p is None:
        pytest.skip("shared/reference/case2_small.safetensors not found (set BICMP_SHARED)")
    ref = safetensors.numpy.load_file(str(p))
    assert ref["input.event_stack"].dtype == np.float32
    got = model.run_tensors(ref["input.image"], ref["input.event_stack"], ref["input.event_voxel"])
    check("output.disparity", got["output.disparity"], ref["output.disparity"])
    for k in range(12):
        check(f"iter.pred.{k:02}", got[f"iter.pred.{k:02}"], ref[f"iter.pred.{k:02}"])


def test_precision():
    with pytest.raises(ValueError, match="f16 is not available in this build"):
        bicmp.Model.seeded(backend="cpu", precision="f16")
    with pytest.raises(ValueError, match="'f64' is not a precision"):
        bicmp.Model.seeded(backend="cpu", precision="f64")


# ---------------------------------------------------------------------------------------
# Model.infer: the whole pipeline
# ---------------------------------------------------------------------------------------


def test_infer_equals_the_demo(model, tmp_path):
    out = tmp_path / "demo"
    cli("demo", "--backend", "cpu", "--size", "64x48", "--out", out)
    summary = json.loads((out / "summary.json").read_text())
    want = read_exr(out / "disparity.exr")
    for frame in [FRAME, rgb(FRAME)]:
        d = model.infer(frame, EVENTS, T_US, CALIB, RMAP, size=(64, 48))
        assert d.shape == (48, 64) and np.array_equal(d, want)
    # The warp cache's frame, in-memory events and map, a calibration dict: the same.
    with h5py.File(RMAP, "r") as f:
        rmap = f["rectify_map"][:]
    d = model.infer(rgb(WARPED), bicmp.read_events(EVENTS), T_US, calibration_dict(), rmap,
                    frame_warped=True, size=(64, 48))
    assert np.array_equal(d, want)
    region = summary["region"]
    x0, y0 = region["x0"], region["y0"]
    assert (x0, y0) == (288, 216)
    assert np.array_equal(bicmp.depth(d, CALIB, origin=(x0, y0)), read_exr(out / "depth.exr"), equal_nan=True)
    warped = bicmp.warp_frame(FRAME, CALIB)[y0:y0 + 48, x0:x0 + 64]
    assert np.array_equal(read_png(out / "frame_warped.png")[..., ::-1], warped)


def small_rig(d):
    """A 70x50 event camera (padded to 80x64 by the network) with a 144x108 frame camera:
    calibration (JSON is YAML), events (.npz), a rectify map (.h5) and a frame (.png)."""
    import cv2

    cal = calibration_dict()
    for cam, (k, res) in {
        "camRect0": ([56.0, 56.0, 35.0, 25.0], [70, 50]),
        "camRect1": ([115.27, 115.27, 71.89, 54.13], [144, 108]),
        "camRect2": ([115.27, 115.27, 71.89, 54.13], [144, 108]),
        "camRect3": ([56.0, 56.0, 35.0, 25.0], [70, 50]),
    }.items():
        cal["intrinsics"][cam]["camera_matrix"] = k
        cal["intrinsics"][cam]["resolution"] = res
    cal["disparity_to_depth"]["cams_03"] = [[1.0, 0.0, 0.0, -35.0], [0.0, 1.0, 0.0, -25.0],
                                            [0.0, 0.0, 0.0, 56.0], [0.0, 0.0, 1 / 0.6, 0.0]]
    (d / "cam.yaml").write_text(json.dumps(cal))
    rng = np.random.default_rng(15)
    n = 200_000
    ev = {
        "t": np.sort(rng.integers(1_000_000, 2_000_000, n)).astype(np.int64),
        "x": rng.integers(0, 70, n).astype(np.uint16),
        "y": rng.integers(0, 50, n).astype(np.uint16),
        "p": rng.integers(0, 2, n).astype(np.uint8),
    }
    np.savez(d / "ev.npz", **ev)
    y, x = np.mgrid[0:50, 0:70].astype(np.float32)
    rmap = np.stack([x * 0.97 + 1.3, y * 1.02 - 0.4], axis=-1).astype(np.float32)
    with h5py.File(d / "map.h5", "w") as f:
        f["rectify_map"] = rmap
    frame = rng.integers(0, 256, (108, 144, 3)).astype(np.uint8)
    cv2.imwrite(str(d / "frame.png"), frame[..., ::-1])
    return cal, ev, rmap, frame, 1_900_000


def test_infer_equals_cli_infer_on_a_padded_size(model, seeded_file, tmp_path):
    cal, ev, rmap, frame, t = small_rig(tmp_path)
    r = cli("infer", "--weights", seeded_file, "--frame", tmp_path / "frame.png", "--calib", tmp_path / "cam.yaml",
            "--events", tmp_path / "ev.npz", "--rectify-map", tmp_path / "map.h5", "--t-us", t,
            "--out", tmp_path / "d.exr", "--depth", tmp_path / "z.exr", "--backend", "cpu")
    assert "padded" in r.stderr
    want = read_exr(tmp_path / "d.exr")
    assert want.shape == (50, 70)
    for args in [
        (tmp_path / "frame.png", tmp_path / "ev.npz", t, tmp_path / "cam.yaml", tmp_path / "map.h5"),
        (frame, ev, t, cal, rmap),
    ]:
        d = model.infer(*args)
        assert d.shape == (50, 70) and np.array_equal(d, want)
    assert np.array_equal(bicmp.depth(d, cal), read_exr(tmp_path / "z.exr"), equal_nan=True)


def readme_example():
    text = (ROOT / "README.md").read_text()
    m = re.search(r"```python\n(# bicmp from Python:.*?)```", text, re.S)
    assert m, "README.md has no Python example"
    return m.group(1)


def test_readme_python_example_runs_as_written(seeded_file, tmp_path):
    # The README's example, with three substitutions: bicmp's seeded weights on the CPU
    # backend, and the small rig in the DSEC layout for the bundled sequence (the network at
    # 640x480 costs a minute on CI's 2 cores).
    cal, ev, rmap, frame, t = small_rig(tmp_path)
    seq = tmp_path / "seq"
    (seq / "calibration").mkdir(parents=True)
    (seq / "events" / "right").mkdir(parents=True)
    (seq / "images" / "left" / "rectified").mkdir(parents=True)
    (seq / "calibration" / "cam_to_cam.yaml").write_text(json.dumps(cal))
    t_offset = int(ev["t"][0])
    with h5py.File(seq / "events" / "right" / "events.h5", "w") as f:
        for k in "xyp":
            f[f"events/{k}"] = ev[k]
        f["events/t"] = (ev["t"] - t_offset).astype(np.uint32)
        f["t_offset"] = np.int64(t_offset)
    (tmp_path / "map.h5").rename(seq / "events" / "right" / "rectify_map.h5")
    (tmp_path / "frame.png").rename(seq / "images" / "left" / "rectified" / "000002.png")
    code = readme_example()
    for old, new in [('"tests/data/dsec-mini/test/synth_00_a"', repr(str(seq))),
                     ("t_us = 49599402840", f"t_us = {t}"),
                     ('bicmp.Model("bicmp-weights.safetensors")', f'bicmp.Model({str(seeded_file)!r}, backend="cpu")')]:
        assert code.count(old) == 1, old
        code = code.replace(old, new)
    env = {}
    exec(compile(code, "README.md", "exec"), env)
    assert env["disparity"].shape == (50, 70) and env["depth"].shape == (50, 70)
    assert np.array_equal(env["disparity"], env["model"].infer(frame, ev, t, cal, rmap))
    assert len(env["ev"]) == int(((ev["t"] >= t - 50_000) & (ev["t"] < t)).sum())


def test_infer_checks_before_running(model, tmp_path):
    cal, ev, rmap, frame, t = small_rig(tmp_path)
    with pytest.raises(ValueError, match="outside the recording"):
        model.infer(frame, ev, 10, cal, rmap)
    with pytest.raises(ValueError, match=r"frame: the frame is 70x50 but the frame camera \(camRect1 in calibration\) is 144x108"):
        model.infer(np.zeros((50, 70, 3), np.uint8), ev, t, cal, rmap)
    with pytest.raises(ValueError, match=r"^events: event 0 of the window has raw coordinates \(66, 1\) outside the rectify map \(60x40"):
        model.infer(frame, ev, t, cal, rmap[:40, :60])
    with pytest.raises(ValueError, match="too small for the network"):
        model.infer(frame, ev, t, cal, rmap, size=(16, 16))


# ---------------------------------------------------------------------------------------
# evaluate, convert_checkpoint
# ---------------------------------------------------------------------------------------


def test_evaluate_equals_cli_eval(tmp_path):
    import cv2

    rng = np.random.default_rng(3)
    preds, gts = [], []
    pred_dir = tmp_path / "pred" / "synth_00_a"
    pred_dir.mkdir(parents=True)
    for k in ["000002", "000004"]:
        gt = read_png(SEQ / "disparity" / "event" / f"{k}.png")
        assert gt.dtype == np.uint16
        noise = rng.integers(-1200, 1200, gt.shape)
        pred = np.clip(gt.astype(np.int64) + noise, 0, 65535).astype(np.uint16)
        cv2.imwrite(str(pred_dir / f"{k}.png"), pred)
        preds.append(pred)
        gts.append(gt)
    out = tmp_path / "m.json"
    cli("eval", "--pred", tmp_path / "pred", "--gt", SEQ, "--json", out)
    want = json.loads(out.read_text())
    assert bicmp.evaluate(tmp_path / "pred", SEQ) == want
    # Arrays: the DSEC encoding (uint16) and the same disparities as floats.
    for p, g in [(preds, gts), (np.stack(preds), np.stack(gts)),
                 ([x.astype(np.float32) / 256 for x in preds], [x.astype(np.float64) / 256 for x in gts])]:
        got = bicmp.evaluate(p, g)
        for key in ["mean_over_images", "mean_over_pixels", "n_images", "n_valid_pixels", "skipped"]:
            assert got[key] == want[key], key
        assert [{k: v for k, v in i.items() if k != "index"} for i in got["per_image"]] == [
            {k: v for k, v in i.items() if k not in ("file", "pred", "gt")} for i in want["per_image"]]
    one = bicmp.evaluate(preds[0], gts[0])
    assert one["per_image"][0]["index"] == 0 and one["n_images"] == 1


def write_pth(path, tensors):
    """A PyTorch zip checkpoint as the official code saves final.pth (`torch.save({'model':
    state_dict})`, pickle protocol 2), written without torch: the tensors are pickled as
    torch._utils._rebuild_tensor_v2 of typed storages, through stand-ins for those globals."""
    import collections
    import pickle
    import types
    import zipfile

    torch, utils = types.ModuleType("torch"), types.ModuleType("torch._utils")

    def _rebuild_tensor_v2(*args):
        raise AssertionError("only pickled, never called")

    _rebuild_tensor_v2.__module__ = "torch._utils"
    _rebuild_tensor_v2.__qualname__ = "_rebuild_tensor_v2"
    utils._rebuild_tensor_v2 = _rebuild_tensor_v2
    torch._utils = utils
    kinds = {np.dtype("<f4"): "FloatStorage", np.dtype("<i8"): "LongStorage"}
    for name in kinds.values():
        setattr(torch, name, type(name, (), {"__module__": "torch"}))

    class Storage:
        def __init__(self, key, a):
            self.key, self.a = key, a

    class Tensor:
        def __init__(self, storage):
            self.storage = storage

        def __reduce__(self):
            a = self.storage.a
            stride = tuple(s // a.itemsize for s in a.strides)
            return _rebuild_tensor_v2, (self.storage, 0, a.shape, stride, False, collections.OrderedDict())

    class Pickler(pickle.Pickler):
        def persistent_id(self, obj):
            if isinstance(obj, Storage):
                return ("storage", getattr(torch, kinds[obj.a.dtype]), obj.key, "cpu", obj.a.size)
            return None

    arrays = [np.ascontiguousarray(v) for v in tensors.values()]
    state = collections.OrderedDict((k, Tensor(Storage(str(i), a))) for i, (k, a) in enumerate(zip(tensors, arrays)))
    saved = {k: sys.modules.get(k) for k in ("torch", "torch._utils")}
    sys.modules.update({"torch": torch, "torch._utils": utils})
    try:
        pkl = io.BytesIO()
        Pickler(pkl, protocol=2).dump({"model": state})
    finally:
        for k, v in saved.items():
            if v is None:
                sys.modules.pop(k, None)
            else:
                sys.modules[k] = v
    with zipfile.ZipFile(path, "w", zipfile.ZIP_STORED) as z:
        z.writestr("archive/data.pkl", pkl.getvalue())
        for i, a in enumerate(arrays):
            z.writestr(f"archive/data/{i}", a.tobytes())
        z.writestr("archive/version", "3\n")


def test_convert_checkpoint_of_a_whole_checkpoint_equals_cli(seeded_file, tmp_path, capfd):
    # bicmp's seeded weights (every key inference reads) as a final.pth.
    want = safetensors.numpy.load_file(str(seeded_file))
    pth = tmp_path / "final.pth"
    write_pth(pth, want)
    out = tmp_path / "py.safetensors"
    got = bicmp.convert_checkpoint(pth, out)
    assert got == out and isinstance(got, pathlib.Path)
    printed = capfd.readouterr().out  # the CLI's summary
    assert f"wrote {out}: {len(want)} tensors" in printed and "keys the model needs that are missing: none" in printed
    r = cli("weights", "convert", pth, tmp_path / "cli.safetensors")
    assert printed.replace("py.safetensors", "cli.safetensors") == r.stdout
    assert out.read_bytes() == (tmp_path / "cli.safetensors").read_bytes()
    conv = safetensors.numpy.load_file(str(out))
    assert sorted(conv) == sorted(want)
    for k in want:
        assert conv[k].dtype == want[k].dtype and np.array_equal(conv[k], want[k]), k


def test_convert_checkpoint_equals_cli(tmp_path):
    pth = DATA / "weights" / "case7_checkpoint.pth"
    # The 12-tensor checkpoint cannot run the model: the CLI's refusal, nothing written.
    msg = cli_error("weights", "convert", pth, tmp_path / "cli.safetensors")
    with pytest.raises(ValueError) as e:
        bicmp.convert_checkpoint(pth, tmp_path / "py.safetensors")
    assert str(e.value) == msg.replace("cli.safetensors", "py.safetensors")
    assert not (tmp_path / "py.safetensors").exists()
    # With force it is written, byte for byte what the CLI writes.
    cli_error("weights", "convert", "--force", pth, tmp_path / "cli.safetensors")
    with pytest.raises(ValueError, match="was written"):
        bicmp.convert_checkpoint(pth, tmp_path / "py.safetensors", force=True)
    assert (tmp_path / "py.safetensors").read_bytes() == (tmp_path / "cli.safetensors").read_bytes()


# ---------------------------------------------------------------------------------------
# Bad input: one clear exception naming the argument or the file, the CLI's message
# ---------------------------------------------------------------------------------------


def test_missing_files_raise_file_not_found_with_the_cli_message(tmp_path):
    missing = tmp_path / "missing.h5"
    msg = cli_error("events", "info", missing)
    with pytest.raises(FileNotFoundError) as e:
        bicmp.read_events(missing)
    assert str(e.value) == msg and e.value.errno == 2
    with pytest.raises(FileNotFoundError):
        bicmp.represent(missing, T_US)
    with pytest.raises(FileNotFoundError):
        bicmp.represent(EVENTS, T_US, rectify_map=missing)
    with pytest.raises(FileNotFoundError):
        bicmp.warp_frame(tmp_path / "missing.png", CALIB)
    with pytest.raises(FileNotFoundError):
        bicmp.warp_frame(FRAME, tmp_path / "missing.yaml")
    msg = cli_error("run-tensors", "--weights", tmp_path / "w.safetensors", "--input", "x", "--output", tmp_path / "o")
    with pytest.raises(FileNotFoundError) as e:
        bicmp.Model(tmp_path / "w.safetensors", backend="cpu")
    assert str(e.value) == msg
    msg = cli_error("eval", "--pred", tmp_path / "p", "--gt", SEQ)
    with pytest.raises(FileNotFoundError) as e:
        bicmp.evaluate(tmp_path / "p", SEQ)
    assert str(e.value) == msg
    with pytest.raises(IsADirectoryError):
        bicmp.read_events(tmp_path)


def test_bad_files_raise_value_error_with_the_cli_message(tmp_path):
    bad = tmp_path / "bad.h5"
    bad.write_bytes(b"not an hdf5 file at all")
    msg = cli_error("events", "info", bad)
    with pytest.raises(ValueError) as e:
        bicmp.read_events(bad)
    assert str(e.value) == msg


def test_wrong_dtypes(model, case2):
    img, st, vx = case2["input.image"], case2["input.event_stack"], case2["input.event_voxel"]
    with pytest.raises(ValueError, match="image: dtype int32, expected float32"):
        model(img.astype(np.int32), st, vx)
    with pytest.raises(ValueError, match=r"image: dtype uint8, expected float32 \(float16 and float64 are converted\)"):
        model(np.zeros((3, 80, 144), np.uint8), st, vx)
    with pytest.raises(ValueError, match="stack: dtype int64, expected float32 .*int8 and int16 are converted"):
        model(img, st.astype(np.int64), vx)
    with pytest.raises(ValueError, match="stack: dtype bool"):
        model(img, st.astype(bool), vx)
    with pytest.raises(ValueError, match="frame: dtype float32, expected uint8"):
        bicmp.warp_frame(rgb(FRAME).astype(np.float32), CALIB)
    ev = {"t": np.arange(10, dtype=np.int64), "x": np.zeros(10, np.uint16), "y": np.zeros(10, np.uint16), "p": np.zeros(10, np.uint8)}
    with pytest.raises(ValueError, match=r"events\['t'\]: dtype float64, expected int64 microseconds"):
        bicmp.represent({**ev, "t": ev["t"] * 1e-6}, 5)
    with pytest.raises(ValueError, match=r"events\['x'\]: value -1 is outside 0..65535"):
        bicmp.represent({**ev, "x": np.full(10, -1)}, 5)
    with pytest.raises(ValueError, match=r"events\['p'\]: value 2 is outside -1..1"):
        bicmp.represent({**ev, "p": np.full(10, 2)}, 5)
    with pytest.raises(ValueError, match="disparity: dtype int64"):
        bicmp.depth(np.zeros((4, 4), np.int64), CALIB)
    with pytest.raises(ValueError, match=r"pred\[0\]: dtype int64, expected float disparity"):
        bicmp.evaluate([np.zeros((4, 4), np.int64)], [np.zeros((4, 4))])
    with pytest.raises(ValueError, match="rectify_map: dtype int64"):
        bicmp.represent(ev, 5, rectify_map=np.zeros((480, 640, 2), np.int64))


def test_wrong_shapes(model, case2):
    img, st, vx = case2["input.image"], case2["input.event_stack"], case2["input.event_voxel"]
    with pytest.raises(ValueError, match=r"image: shape \(80, 144\), expected \(1, 3, H, W\) or \(3, H, W\)"):
        model(img[0, 0], st, vx)
    with pytest.raises(ValueError, match=r"stack: shape \(9, 80, 144\)"):
        model(img, np.zeros((9, 80, 144), np.float32), vx)
    with pytest.raises(ValueError, match="voxel is 80x128 .* but the image is 80x144"):
        model(img, st, vx[..., :128])
    with pytest.raises(ValueError, match="too small for the network"):
        model(img[..., :16, :16], st[:, :, :16, :16], vx[..., :16, :16])
    with pytest.raises(ValueError, match=r"frame: shape \(1080, 1440\), expected \(H, W, 3\)"):
        bicmp.warp_frame(rgb(FRAME)[..., 0], CALIB)
    with pytest.raises(ValueError, match="frame: the frame is 640x480 but the frame camera"):
        bicmp.warp_frame(rgb(WARPED), CALIB)
    with pytest.raises(ValueError, match=r"rectify_map: shape \(480, 640\), expected \(H, W, 2\)"):
        bicmp.represent(EVENTS, T_US, rectify_map=np.zeros((480, 640), np.float32))
    with pytest.raises(ValueError, match="events: t has 3 values but x has 2"):
        bicmp.represent({"t": [1, 2, 3], "x": [0, 0], "y": [0, 0, 0], "p": [0, 0, 0]}, 5)
    with pytest.raises(ValueError, match=r"events\['t'\]: shape \(3, 1\), expected a 1-D array"):
        bicmp.represent({"t": np.zeros((3, 1), np.int64), "x": [0], "y": [0], "p": [0]}, 5)
    with pytest.raises(ValueError, match="pred holds 2 maps but gt holds 1"):
        bicmp.evaluate(np.zeros((2, 4, 4)), np.zeros((4, 4)))
    with pytest.raises(ValueError, match="height x width"):
        bicmp.represent(EVENTS, T_US, height=0)


def test_unsorted_events():
    ev = bicmp.read_events(DATA / "formats" / "synth_00_a_first20k_dsec_plain.h5")
    shuffled = ev.copy()
    shuffled[[100, 101]] = shuffled[[101, 100]]
    shuffled["t"][100] += 1  # a strict decrease at event 101
    with pytest.raises(ValueError, match=r"events: t decreases at event 101 .*: events must be sorted by time"):
        bicmp.represent(shuffled, int(ev["t"][-1]))


def test_missing_keys():
    ev = bicmp.read_events(DATA / "formats" / "synth_00_a_first20k_dsec_plain.h5")
    with pytest.raises(ValueError, match="events: no field 'p' \\(or 'on', 'polarity'\\)"):
        bicmp.represent({"t": ev["t"], "x": ev["x"], "y": ev["y"]}, int(ev["t"][-1]))
    with pytest.raises(ValueError, match="events: got an array of dtype int64"):
        bicmp.represent(ev["t"], int(ev["t"][-1]))
    # faery's field name 'on' for the polarity.
    faery = np.zeros(3, dtype=[("t", "<u8"), ("x", "<u2"), ("y", "<u2"), ("on", "?")])
    faery["t"] = [1, 2, 3]
    bicmp.represent(faery, 4, height=10, width=10)
    cal = calibration_dict()
    del cal["intrinsics"]["camRect1"]["resolution"]
    with pytest.raises(ValueError, match="^calibration: key intrinsics.camRect1.resolution is missing$"):
        bicmp.warp_frame(FRAME, cal)
    cal = calibration_dict()
    del cal["disparity_to_depth"]
    with pytest.raises(ValueError, match="calibration: key disparity_to_depth is missing"):
        bicmp.depth(np.zeros((4, 4), np.float32), cal)
    loop = {"intrinsics": {}}
    loop["intrinsics"]["self"] = loop
    with pytest.raises(ValueError, match="nested more than 64 levels deep"):
        bicmp.warp_frame(FRAME, loop)
    with pytest.raises(ValueError, match="calibration: got a list"):
        bicmp.warp_frame(FRAME, [1, 2])


def test_weights_that_do_not_fit(tmp_path):
    bad = tmp_path / "bad.safetensors"
    safetensors.numpy.save_file({"fnet.conv1.weight": np.zeros((3, 3), np.float32)}, str(bad))
    msg = cli_error("weights", "check", bad)
    with pytest.raises(ValueError) as e:
        bicmp.Model(bad, backend="cpu")
    assert str(e.value).split(":")[0] == msg.split(":")[0] == str(bad)
    with pytest.raises(ValueError, match="weights: expected the path of a safetensors"):
        bicmp.Model(np.zeros(3), backend="cpu")


def test_bad_backend():
    with pytest.raises(ValueError, match="backend: 'tpu' is not a backend: use 'auto', 'gpu' or 'cpu'"):
        bicmp.represent(EVENTS, T_US, backend="tpu")


# ---------------------------------------------------------------------------------------
# Behaviour: the GIL, copies, Ctrl-C, stubs
# ---------------------------------------------------------------------------------------


def test_computation_releases_the_gil(model, case2):
    inputs = (case2["input.image"], case2["input.event_stack"], case2["input.event_voxel"])
    model(*inputs)  # compiled before timing
    done = threading.Event()
    spent = []

    def work():
        t = time.perf_counter()
        model(*inputs)
        bicmp.represent(EVENTS, T_US, rectify_map=RMAP)
        spent.append(time.perf_counter() - t)
        done.set()

    th = threading.Thread(target=work)
    th.start()
    ticks = 0
    while not done.is_set():
        ticks += 1
    th.join()
    # With the GIL held through the calls this thread could not run meanwhile (a few ticks
    # before and after at most); released, it counts all along.
    assert spent[0] > 0.2
    assert ticks > 10_000, ticks


def traced_peak(fn):
    tracemalloc.start()
    try:
        fn()
        return tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


def test_arrays_are_read_in_place_or_converted(model, case2):
    # numpy reports its allocations to tracemalloc; bicmp's own buffers and its results
    # (moved from Rust into numpy) are not numpy allocations. A contiguous int64/uint16/uint8
    # event dict is read in place: no numpy allocation of its size; a strided t is converted.
    n = 1_000_000
    t = np.arange(n, dtype=np.int64)
    ev = {"t": t, "x": (t % 640).astype(np.uint16), "y": (t % 480).astype(np.uint16), "p": (t % 2).astype(np.uint8)}
    peak = traced_peak(lambda: bicmp.represent(ev, n, backend="cpu"))
    assert peak < t.nbytes // 4, peak
    strided = {**ev, "t": np.repeat(t, 2)[::2]}  # the same values, every other int64
    assert not strided["t"].flags.c_contiguous
    peak_conv = traced_peak(lambda: bicmp.represent(strided, n, backend="cpu"))
    assert peak_conv >= t.nbytes, peak_conv
    a, b = bicmp.represent(ev, n), bicmp.represent(strided, n)
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
    # Network inputs: read in place (the int8 stack is widened by bicmp, not by numpy);
    # Fortran order, and a big-endian float64 sliced view, give the same result.
    img, st, vx = case2["input.image"], case2["input.event_stack"], case2["input.event_voxel"]
    d = model(img, st, vx)
    assert traced_peak(lambda: model(img, st, vx)) < img.nbytes
    big = np.zeros((1, 3, 80, 300), ">f8")
    big[..., 10:154] = img
    view = big[..., 10:154]
    assert not view.flags.c_contiguous and view.dtype == np.dtype(">f8")
    for im in [np.asfortranarray(img), view]:
        assert np.array_equal(model(im, st, vx), d)


def test_ctrl_c_interrupts_infer_between_stages(tmp_path):
    # A whole-sensor infer: the network alone takes many seconds on the CPU backend (20 s
    # and more on a 2-core machine); reading and representing 5.29M events (case 1) takes about
    # a second. SIGINT during the first stage must stop the call before the network runs.
    script = tmp_path / "interrupt.py"
    script.write_text(textwrap.dedent(f"""
        import os, signal, threading, time, sys
        import bicmp
        # Python's own SIGINT handler, also where this process inherited SIGINT ignored (a
        # background job of a non-interactive shell), where Python installs none.
        signal.signal(signal.SIGINT, signal.default_int_handler)
        m = bicmp.Model.seeded(backend="cpu")
        def interrupt():
            time.sleep(0.3)
            os.kill(os.getpid(), signal.SIGINT)
        threading.Thread(target=interrupt).start()
        t0 = time.perf_counter()
        try:
            m.infer({str(FRAME)!r}, {str(DATA / "case1" / "events.h5")!r}, 49599395523, {str(CALIB)!r})
            print("finished", time.perf_counter() - t0)
        except KeyboardInterrupt:
            print("interrupted", time.perf_counter() - t0)
    """))
    r = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    what, secs = r.stdout.split()
    assert what == "interrupted", r.stdout
    assert float(secs) < 10, r.stdout


def test_typed_stubs_ship_and_match_the_module(tmp_path):
    pkg = pathlib.Path(bicmp.__file__).parent
    assert (pkg / "py.typed").exists() and (pkg / "_bicmp.pyi").exists()
    r = subprocess.run([sys.executable, "-m", "mypy.stubtest", "bicmp._bicmp", "--ignore-missing-stub"],
                       capture_output=True, text=True, cwd=tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
    # An editor's type checker completes and checks calls through the stubs.
    (tmp_path / "use.py").write_text(textwrap.dedent("""
        import numpy as np
        import bicmp
        m = bicmp.Model.seeded(backend="cpu")
        s, v = bicmp.represent("events.h5", 0, rectify_map=None)
        d = m(np.zeros((3, 32, 32), np.float32), s, v)
        reveal_type(d)
        bicmp.represent("events.h5", "not a time")
    """))
    r = subprocess.run([sys.executable, "-m", "mypy", "--no-incremental", "use.py"], capture_output=True, text=True, cwd=tmp_path)
    # numpy's typing spells float32 as floating[_32Bit].
    assert 'Revealed type is "numpy.ndarray[' in r.stdout and "floating[numpy._typing._nbit_base._32Bit]" in r.stdout, r.stdout
    assert 'Argument 2 to "represent" has incompatible type "str"; expected "int"' in r.stdout, r.stdout
    assert "Found 1 error" in r.stdout, r.stdout


def test_set_threads_refuses_bad_counts():
    # 0 and more than 1024 are refused before the thread pool is touched (whatever other
    # tests already ran), with the CLI's one-line message.
    for n in (0, 5000):
        with pytest.raises(ValueError, match=r"^threads: \d+ is out of range \(1\.\.=1024\)$"):
            bicmp.set_threads(n)
