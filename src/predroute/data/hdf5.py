"""LIBERO's HDF5 layout, written and read (DESIGN.md, "Data schema"; paper Appendix B.1).

One file holds `data/demo_<i>/` groups, as LIBERO's `scripts/create_dataset.py` writes them:

    data.attrs: env_name, problem_info (JSON with "language_instruction"), env_args (JSON),
                macros_image_convention ("opengl" = rows stored bottom-up, "opencv" = upright),
                num_demos, total (frames in all demos), bddl_file_name (official files only)
    data/demo_<i>/obs/agentview_rgb    (T, H, W, 3) uint8 main camera
    data/demo_<i>/obs/eye_in_hand_rgb  (T, H, W, 3) uint8 wrist camera (optional here)
    data/demo_<i>/obs/ee_pos (T, 3), ee_ori (T, 3), ee_states (T, 6), gripper_states (T, 2)
    data/demo_<i>/actions (T, 7), states (T, S), robot_states (T, R), rewards (T,), dones (T,)
        (`states`: the simulator's flattened states when the episode has them, Episode.sim_states;
        for the embedded tabletop, eef, finger and object positions from the ground truth)
    data/demo_<i>.attrs: num_samples

Ground truth that official files lack lives in an extra group `data/demo_<i>/gt/` with one dataset per
`GroundTruth` field; pixel coordinates there are (row, col) in the STORED image orientation.
Files this module writes also carry per-demo attrs `task_id`, `suite`, `language_instruction` and
`meta` (JSON), since one of our files may hold several tasks; an official file holds one task, its
instruction in `problem_info`, and its task id is its task's place in the benchmark's order
(`libero_tasks.TASK_ORDER`) when its folder names a LIBERO suite, else its position in the sorted folder.

The reader honours `macros_image_convention`: it hands frames upright to everything downstream and
converts ground-truth rows to match. Pixel coordinates follow the array convention: integer values
are pixel centres, so `frame[round(r), round(c)]` is the pixel at (r, c) and an upside-down copy of
an H-row image maps r to H - 1 - r.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from predroute.data.schema import Episode, GroundTruth
from predroute.errors import UserError
from predroute.io import atomic_path

IMAGE_CONVENTIONS = ("opencv", "opengl")  # robosuite's macros.IMAGE_CONVENTION values
COMPRESSIONS = ("lzf", "gzip", "none")
FORMAT_VERSION = 1  # data.attrs["predroute_format"]: files this module wrote
_CHUNK_FRAMES = 32  # frames per HDF5 chunk and per read-and-resize step
_PIXEL_FIELDS = ("object_centers_px", "eef_px")  # main-camera pixel coordinates in gt/
_WRIST_PIXEL_FIELDS = ("wrist_object_centers_px",)
_FINGER_HALF_OPENING_M = 0.04  # Panda finger travel: gt.gripper in [0, 1] -> gripper_states (m)


@dataclass(frozen=True)
class DemoInfo:
    """What `describe` learns about one demo without reading its frames."""

    file: Path  # the .hdf5 file
    demo: str  # "demo_<i>"
    length: int  # T
    image_shape: tuple[int, int, int]  # (H, W, 3) as stored
    task_id: int  # task within its suite
    suite: str  # suite name, "" when unknown
    instruction: str  # language instruction
    convention: str  # macros_image_convention of the file
    has_gt: bool  # whether a gt/ group is present
    has_wrist: bool  # whether obs/eye_in_hand_rgb is present


# ----------------------------------------------------------------------------------------- paths
def hdf5_files(path_or_folder: str | os.PathLike) -> list[Path]:
    """One file, or the sorted `*.hdf5` / `*.h5` files of a folder (LIBERO ships one file per task)."""
    path = Path(path_or_folder)
    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.suffix in (".hdf5", ".h5") and p.is_file())
        if not files:
            raise UserError(f"{path}: folder holds no *.hdf5 files; expected LIBERO per-task demo files")
        return files
    if not path.exists():
        raise UserError(f"{path}: no such file or folder; expected a LIBERO-layout .hdf5 file or a folder of them")
    return [path]


def _open(path: Path) -> h5py.File:
    try:
        return h5py.File(path, "r")
    except OSError as err:
        reason = str(err).splitlines()[0] if str(err) else type(err).__name__
        raise UserError(f"{path}: not a readable HDF5 file ({reason}); expected a LIBERO-layout .hdf5 file") from None


# ------------------------------------------------------------------------------------ validation
def _dataset(group: h5py.Group, key: str, path: Path, what: str, *, kinds: str, ndim: int,
             tail: tuple[int | None, ...] = (), length: int | None = None) -> h5py.Dataset:
    """The dataset `group[key]`, checked against dtype kinds, rank, trailing shape and length."""
    name = f"{group.name.lstrip('/')}/{key}"
    if key not in group:
        raise UserError(f"{path}: missing key '{name}'; expected {what}")
    ds = group[key]
    if not isinstance(ds, h5py.Dataset):
        raise UserError(f"{path}: key '{name}' is a group; expected {what}")
    shape = tuple(ds.shape)
    ok = ds.dtype.kind in kinds and len(shape) == ndim
    ok = ok and all(want is None or got == want for got, want in zip(shape[ndim - len(tail):], tail, strict=True))
    ok = ok and (length is None or (ndim > 0 and shape[0] == length))
    if not ok:
        raise UserError(f"{path}: key '{name}' has dtype {ds.dtype} shape {shape}; expected {what}")
    return ds


def _load(ds: h5py.Dataset, path: Path, rows: slice = slice(None)) -> np.ndarray:
    try:
        return ds[rows] if ds.ndim else ds[()]
    except (OSError, ValueError) as err:  # a truncated or corrupt chunk surfaces only when read
        raise UserError(f"{path}: key '{ds.name.lstrip('/')}' cannot be read ({err}); the file is corrupt") from None


def _attr_json(attrs, key: str, path: Path, where: str = "data") -> dict:
    raw = attrs.get(key)
    if raw is None:
        return {}
    try:
        value = json.loads(raw.decode() if isinstance(raw, bytes) else str(raw))
    except json.JSONDecodeError:
        raise UserError(f"{path}: attribute '{where}.attrs[{key}]' is not JSON; expected a JSON object") from None
    return value if isinstance(value, dict) else {}


def _attr_str(attrs, key: str, default: str = "") -> str:
    raw = attrs.get(key, default)
    return raw.decode() if isinstance(raw, bytes) else str(raw)


def _demo_keys(data: h5py.Group) -> list[str]:
    keys = [k for k in data.keys() if k.startswith("demo_") and k[5:].isdigit()]
    return sorted(keys, key=lambda k: int(k[5:]))  # demo_10 after demo_9


# ---------------------------------------------------------------------------------------- describe
def describe(path_or_folder: str | os.PathLike) -> list[DemoInfo]:
    """Every demo of one file or a folder of per-task files, without reading frames."""
    files = hdf5_files(path_or_folder)
    infos = []
    for file_index, path in enumerate(files):
        with _open(path) as f:
            infos += _describe_file(f, path, file_index if len(files) > 1 else 0)
    return infos


def _describe_file(f: h5py.File, path: Path, file_task_id: int) -> list[DemoInfo]:
    if "data" not in f or not isinstance(f["data"], h5py.Group):
        raise UserError(f"{path}: missing key 'data'; expected LIBERO's layout data/demo_<i>/...")
    data = f["data"]
    convention = _attr_str(data.attrs, "macros_image_convention", "opengl")  # robosuite's default
    if convention not in IMAGE_CONVENTIONS:
        raise UserError(f"{path}: attribute 'data.attrs[macros_image_convention]' is {convention!r}; "
                        f"expected one of {IMAGE_CONVENTIONS}")
    instruction = str(_attr_json(data.attrs, "problem_info", path).get("language_instruction", ""))
    suite = _attr_str(data.attrs, "suite", path.parent.name if path.parent.name.startswith("libero") else "")
    keys = _demo_keys(data)
    if not keys:
        raise UserError(f"{path}: key 'data' holds no demo_<i> groups; expected LIBERO's layout data/demo_<i>/...")
    infos = []
    for key in keys:
        demo = data[key]
        if not isinstance(demo, h5py.Group) or "obs" not in demo or not isinstance(demo["obs"], h5py.Group):
            raise UserError(f"{path}: missing key 'data/{key}/obs'; expected a group with agentview_rgb")
        frames = _dataset(demo["obs"], "agentview_rgb", path, "uint8 (T, H, W, 3) frames",
                          kinds="u", ndim=4, tail=(None, None, 3))
        if frames.dtype != np.uint8:
            raise UserError(f"{path}: key 'data/{key}/obs/agentview_rgb' has dtype {frames.dtype}; expected uint8")
        infos.append(DemoInfo(
            file=path, demo=key, length=int(frames.shape[0]), image_shape=tuple(frames.shape[1:]),
            task_id=int(demo.attrs.get("task_id", _official_id(suite, path, file_task_id))),
            suite=_attr_str(demo.attrs, "suite", suite),
            instruction=_attr_str(demo.attrs, "language_instruction", instruction),
            convention=convention, has_gt="gt" in demo, has_wrist="eye_in_hand_rgb" in demo["obs"]))
    return infos


def _official_id(suite: str, path: Path, file_task_id: int) -> int:
    """An official file's task id: its task's place in the benchmark's order when the suite is a
    LIBERO one (issue 16, item 5), else its position in the sorted folder."""
    from predroute.data.libero_tasks import official_task_id

    found = official_task_id(suite, path.name) if suite else None
    return file_task_id if found is None else found


# ------------------------------------------------------------------------------------------ images
def area_resize(frames: np.ndarray, size: int | tuple[int, int]) -> np.ndarray:
    """Area (box) resampling of uint8 (T, H, W, 3) frames to (T, h, w, 3).

    Integer factors average each f_h x f_w box exactly (rounding half up) with strided uint16 sums,
    about 15x faster than a float mean; other factors use torch's area mode (adaptive average pooling).
    """
    h, w = (size, size) if isinstance(size, int) else size
    T, H, W, C = frames.shape
    if (H, W) == (h, w):
        return frames
    fh, fw = H // h, W // w
    if H == fh * h and W == fw * w and fh * fw <= 256:  # 256 * 255 + 128 fits in uint16
        rows = frames[:, 0::fh].astype(np.uint16)
        for i in range(1, fh):
            rows += frames[:, i::fh]
        box = rows[:, :, 0::fw].copy()
        for j in range(1, fw):
            box += rows[:, :, j::fw]
        n = fh * fw
        return ((box + n // 2) // n).astype(np.uint8)
    import torch

    x = torch.from_numpy(np.ascontiguousarray(frames)).permute(0, 3, 1, 2).float()
    y = torch.nn.functional.interpolate(x, size=(h, w), mode="area")
    return y.round().clamp(0, 255).to(torch.uint8).permute(0, 2, 3, 1).numpy()


def _read_frames(ds: h5py.Dataset, path: Path, flip: bool, size: int | None) -> np.ndarray:
    """Frames read chunk by chunk (so a full-resolution copy never sits in memory), upright, resized."""
    T, H, W, _ = ds.shape
    h, w = (H, W) if size is None else (size, size)
    out = np.empty((T, h, w, 3), np.uint8)
    for start in range(0, T, _CHUNK_FRAMES):
        block = _load(ds, path, slice(start, start + _CHUNK_FRAMES))
        if flip:
            block = block[:, ::-1]
        out[start:start + len(block)] = area_resize(block, (h, w))
    return out


def flip_rows(px: np.ndarray, height: int) -> np.ndarray:
    """(.., 2) (row, col) pixel coordinates of an H-row image seen upside down (integer = pixel centre)."""
    out = np.array(px, dtype=np.float32, copy=True)
    out[..., 0] = (height - 1) - out[..., 0]
    return out


def scale_px(px: np.ndarray, old: tuple[int, int], new: tuple[int, int]) -> np.ndarray:
    """(.., 2) (row, col) coordinates after area-resizing an (H, W) image to (h, w), pixel centres kept."""
    if tuple(old) == tuple(new):
        return px
    s = np.array([new[0] / old[0], new[1] / old[1]], np.float32)
    return ((px + 0.5) * s - 0.5).astype(np.float32)


# -------------------------------------------------------------------------------------------- read
def read_episodes(path_or_folder: str | os.PathLike, *, image_size: int | None = None, wrist: bool = True,
                  demos: Sequence[DemoInfo] | None = None) -> list[Episode]:
    """Episodes of one file or a folder of per-task files, frames upright (DESIGN.md, "Data schema").

    image_size: area-downsample frames to image_size x image_size while reading (gt pixels scaled),
    e.g. 64 to hold 500 LIBERO-Object episodes in a quarter of the memory. wrist=False skips the
    eye-in-hand frames. demos: read only these (from `describe`), e.g. for a contact sheet.
    Official LIBERO files (no gt/ group) give Episode.gt = None.
    """
    infos = list(describe(path_or_folder) if demos is None else demos)
    episodes: list[Episode] = []
    for path in dict.fromkeys(info.file for info in infos):
        with _open(path) as f:
            episodes += [_read_demo(f, info, image_size, wrist) for info in infos if info.file == path]
    return episodes


def _read_demo(f: h5py.File, info: DemoInfo, image_size: int | None, wrist: bool) -> Episode:
    path, demo = info.file, f["data"][info.demo]
    T, flip = info.length, info.convention == "opengl"
    frames = _read_frames(demo["obs"]["agentview_rgb"], path, flip, image_size)
    actions = _load(_dataset(demo, "actions", path, f"float (T={T}, 7) actions", kinds="f", ndim=2,
                             tail=(7,), length=T), path).astype(np.float32)
    wrist_frames = None
    if wrist and info.has_wrist:
        wds = _dataset(demo["obs"], "eye_in_hand_rgb", path, f"uint8 (T={T}, H, W, 3) frames", kinds="u",
                       ndim=4, tail=(None, None, 3), length=T)
        wrist_frames = _read_frames(wds, path, flip, image_size)
    state = None
    if "robot_states" in demo:
        state = _load(_dataset(demo, "robot_states", path, f"float (T={T}, S) states", kinds="f", ndim=2,
                               length=T), path).astype(np.float32)
    gt = None
    if info.has_gt:
        main = (info.image_shape[:2], frames.shape[1:3])
        wshape = demo["obs"]["eye_in_hand_rgb"].shape[1:3] if info.has_wrist else info.image_shape[:2]
        wsize = (wshape, wshape if image_size is None else (image_size, image_size))
        gt = _read_gt(demo["gt"], path, T, flip, main, wsize)
    meta = _attr_json(demo.attrs, "meta", path, f"data/{info.demo}")
    meta.update(source=str(path), demo=info.demo, image_convention=info.convention)
    return Episode(agentview=frames, actions=actions, instruction=info.instruction, task_id=info.task_id,
                   suite=info.suite, wrist=wrist_frames, state=state, gt=gt, meta=meta)


def _gt_specs(T: int, K: int | None) -> dict[str, tuple[str, int, tuple, str]]:
    """gt/ field -> (dtype kinds, rank, trailing shape, what is expected)."""
    return {
        "object_centers_px": ("fiu", 3, (K, 2), f"float (T={T}, K, 2) (row, col) pixels"),
        "eef_px": ("fiu", 2, (2,), f"float (T={T}, 2) (row, col) pixels"),
        "eef_pos": ("fiu", 2, (3,), f"float (T={T}, 3) metres"),
        "object_pos": ("fiu", 3, (K, 3), f"float (T={T}, K, 3) metres"),
        "gripper": ("fiu", 1, (), f"float (T={T},) opening in [0, 1]"),
        "success": ("bu", 1, (), f"bool (T={T},)"),
        "wrist_object_centers_px": ("fiu", 3, (K, 2), f"float (T={T}, K, 2) (row, col) wrist pixels"),
        "visible": ("bu", 2, (K,), f"bool (T={T}, K)"),
    }


def _read_gt(g: h5py.Group, path: Path, T: int, flip: bool, main: tuple, wrist: tuple) -> GroundTruth:
    names_ds = _dataset(g, "object_names", path, "(K,) strings", kinds="SOU", ndim=1)
    names = [n.decode() if isinstance(n, bytes) else str(n) for n in _load(names_ds, path)]
    K = len(names)
    target_ds = _dataset(g, "target_index", path, f"integer scalar in [0, {K})", kinds="iu", ndim=0)
    target = int(_load(target_ds, path))
    if not 0 <= target < K:
        raise UserError(f"{path}: key '{target_ds.name.lstrip('/')}' is {target}; expected an index in [0, {K})")
    fields = {}
    for key, (kinds, ndim, tail, what) in _gt_specs(T, K).items():
        if key not in g and key not in ("object_centers_px", "eef_px"):
            continue  # optional field
        value = _load(_dataset(g, key, path, what, kinds=kinds, ndim=ndim, tail=tail, length=T), path)
        value = value.astype(bool) if kinds == "bu" else value.astype(np.float32)
        if key in _PIXEL_FIELDS + _WRIST_PIXEL_FIELDS:
            (old, new) = main if key in _PIXEL_FIELDS else wrist
            value = scale_px(flip_rows(value, old[0]) if flip else value, old, new)
        fields[key] = value
    return GroundTruth(object_names=names, target_index=target, **fields)


# ------------------------------------------------------------------------------------------- write
def write_episodes(path: str | os.PathLike, episodes: Iterable[Episode], *, image_convention: str = "opencv",
                   compression: str = "lzf", env_name: str = "predroute_tabletop",
                   env_args: dict | None = None) -> Path:
    """Write episodes (any iterable, consumed once) to one LIBERO-layout file, atomically.

    image_convention "opencv" stores frames upright; "opengl" stores them upside down the way LIBERO's
    simulator renders them (rows and gt pixel rows flipped), for testing readers. The file appears
    only once complete: it is written to a temporary name beside `path` and renamed.
    """
    if image_convention not in IMAGE_CONVENTIONS:
        raise UserError(f"image_convention {image_convention!r}: expected one of {IMAGE_CONVENTIONS}")
    if compression not in COMPRESSIONS:
        raise UserError(f"compression {compression!r}: expected one of {COMPRESSIONS}")
    path = Path(path)
    with atomic_path(path, suffix=".hdf5") as tmp, h5py.File(tmp, "w") as f:
        _write_file(f, episodes, image_convention, compression, env_name, env_args or {})
    return path


def _write_file(f: h5py.File, episodes: Iterable[Episode], convention: str, compression: str,
                env_name: str, env_args: dict) -> None:
    data = f.create_group("data")
    instructions: dict[int, str] = {}
    suites: set[str] = set()
    total = n = 0
    for n, ep in enumerate(episodes, start=1):
        _write_demo(data.create_group(f"demo_{n - 1}"), ep, convention, compression)
        instructions.setdefault(int(ep.task_id), ep.instruction)
        suites.add(ep.suite)
        total += len(ep)
    single = next(iter(instructions.values())) if len(instructions) == 1 else ""
    problem_info = {"problem_name": f"predroute_{'_'.join(sorted(suites)) or 'tabletop'}",
                    "domain_name": env_name, "language_instruction": single,
                    "language_instructions": {str(k): v for k, v in sorted(instructions.items())}}
    data.attrs.update({
        "env_name": env_name, "problem_info": json.dumps(problem_info), "env_args": json.dumps(env_args,
        default=_json_default), "macros_image_convention": convention, "num_demos": n, "total": total,
        "predroute_format": FORMAT_VERSION})
    if len(suites) == 1:
        data.attrs["suite"] = next(iter(suites))


def _write_demo(g: h5py.Group, ep: Episode, convention: str, compression: str) -> None:
    T = len(ep)
    if ep.agentview.dtype != np.uint8 or ep.agentview.ndim != 4 or ep.agentview.shape[-1] != 3:
        raise UserError(f"episode {g.name}: agentview has dtype {ep.agentview.dtype} shape "
                        f"{ep.agentview.shape}; expected uint8 (T, H, W, 3)")
    if np.shape(ep.actions) != (T, 7):
        raise UserError(f"episode {g.name}: actions have shape {np.shape(ep.actions)}; expected (T={T}, 7)")
    flip = convention == "opengl"
    put = lambda group, key, value: _put(group, key, value, compression)
    obs = g.create_group("obs")
    put(obs, "agentview_rgb", ep.agentview[:, ::-1] if flip else ep.agentview)
    if ep.wrist is not None:
        put(obs, "eye_in_hand_rgb", ep.wrist[:, ::-1] if flip else ep.wrist)
    put(g, "actions", np.asarray(ep.actions, np.float32))
    if ep.state is not None:
        put(g, "robot_states", np.asarray(ep.state, np.float32))
    gt = ep.gt
    if gt is not None:
        _write_libero_obs(g, obs, gt, _orientation(ep), put, write_states=ep.sim_states is None)
        _write_gt(g.create_group("gt"), gt, flip, ep.agentview.shape[1],
                  ep.wrist.shape[1] if ep.wrist is not None else ep.agentview.shape[1], put)
    done = np.zeros(T, np.uint8)
    done[-1] = 1
    success = gt.success if gt is not None and gt.success is not None else done
    if ep.sim_states is not None:
        if len(ep.sim_states) != T:
            raise UserError(f"episode {g.name}: sim_states have {len(ep.sim_states)} rows; expected T={T}")
        put(g, "states", np.asarray(ep.sim_states, np.float64))
    put(g, "rewards", np.asarray(success, np.uint8))
    put(g, "dones", done)
    g.attrs.update({"num_samples": T, "task_id": int(ep.task_id), "suite": ep.suite,
                    "language_instruction": ep.instruction, "meta": json.dumps(ep.meta, default=_json_default)})


def _orientation(ep: Episode) -> np.ndarray:
    """(T, 3) end-effector axis-angle: the state's eef_ax/ay/az columns when meta names them, else 0."""
    fields = list(ep.meta.get("state_fields", []))
    axes = [fields.index(k) for k in ("eef_ax", "eef_ay", "eef_az") if k in fields]
    if ep.state is not None and len(axes) == 3 and ep.state.shape[1] == len(fields):
        return np.asarray(ep.state[:, axes], np.float32)
    return np.zeros((len(ep), 3), np.float32)


def _write_libero_obs(g: h5py.Group, obs: h5py.Group, gt: GroundTruth, ori: np.ndarray, put,
                      write_states: bool = True) -> None:
    """LIBERO's proprioceptive obs keys and, unless the episode carries real simulator states, a
    flattened `states` from the ground truth we have."""
    T, parts = len(ori), []
    if gt.eef_pos is not None:
        eef = np.asarray(gt.eef_pos, np.float32)
        put(obs, "ee_pos", eef)
        put(obs, "ee_ori", ori)
        put(obs, "ee_states", np.concatenate([eef, ori], axis=1))
        parts.append(eef)
    if gt.gripper is not None:
        half = np.asarray(gt.gripper, np.float32)[:, None] * _FINGER_HALF_OPENING_M
        put(obs, "gripper_states", np.concatenate([half, -half], axis=1))  # two finger joints, as Panda's
        parts.append(half)
    if gt.object_pos is not None:
        parts.append(np.asarray(gt.object_pos, np.float32).reshape(T, -1))
    if parts and write_states:
        put(g, "states", np.concatenate(parts, axis=1))


def _write_gt(g: h5py.Group, gt: GroundTruth, flip: bool, height: int, wrist_height: int, put) -> None:
    g.create_dataset("object_names", data=np.array(gt.object_names, dtype=h5py.string_dtype()))
    g.create_dataset("target_index", data=np.int64(gt.target_index))
    for key in _gt_specs(0, None):
        value = getattr(gt, key)
        if value is None:
            continue
        value = np.asarray(value)
        if flip and key in _PIXEL_FIELDS + _WRIST_PIXEL_FIELDS:
            value = flip_rows(value, height if key in _PIXEL_FIELDS else wrist_height)
        put(g, key, value.astype(bool) if value.dtype == bool else value.astype(np.float32))


def _put(group: h5py.Group, key: str, value: np.ndarray, compression: str) -> None:
    value = np.ascontiguousarray(value)
    kwargs = {}
    if value.ndim >= 1 and value.size and compression != "none":
        chunks = (min(len(value), _CHUNK_FRAMES),) + value.shape[1:]
        kwargs = dict(chunks=chunks, compression=compression)
        if compression == "gzip":
            kwargs["compression_opts"] = 4
    group.create_dataset(key, data=value, **kwargs)


def _json_default(value):
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    return str(value)  # paths, enums: kept readable rather than failing the write


# ----------------------------------------------------------------------------------- add gt/ later
def add_ground_truth(path: str | os.PathLike, gts: dict[str, GroundTruth]) -> Path:
    """Write (or replace) the `gt/` group of the named demos of an existing file, atomically.

    gts: demo key ("demo_<i>") -> GroundTruth in the upright convention of the schema; rows are
    flipped to the file's `macros_image_convention` as `write_episodes` does. The file is copied to
    a temporary name beside it, changed there and renamed, so a failure leaves it as it was.
    """
    import shutil

    path = Path(path)
    with atomic_path(path, suffix=".hdf5") as tmp:
        shutil.copyfile(path, tmp)
        with h5py.File(tmp, "r+") as f:
            data = f["data"]
            flip = _attr_str(data.attrs, "macros_image_convention", "opengl") == "opengl"
            for key, gt in gts.items():
                demo = data[key]
                if "gt" in demo:
                    del demo["gt"]
                height = demo["obs"]["agentview_rgb"].shape[1]
                wrist_h = demo["obs"]["eye_in_hand_rgb"].shape[1] if "eye_in_hand_rgb" in demo["obs"] else height
                _write_gt(demo.create_group("gt"), gt, flip, height, wrist_h,
                          lambda group, k, v: _put(group, k, v, "lzf"))
    return path
