"""OBS.json (board observations, the input of camera calibration) and CAMERAS.json (its output).

Both formats are documented in docs/cameras.md. Reading validates everything and raises
CameraFileError with a message that names the file, the camera and the field, e.g.
"OBS.json: cameras[1] (id 2): observations[0].pixels[3]: expected [u, v] numbers".
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from gateway.calibration.cameras import CameraCalibration, CameraObservations, Intrinsics
from gateway.geometry.camera import CameraModel

FloatArray = NDArray[np.float64]

CAMERAS_FORMAT = "wmsn-cameras"
CAMERAS_VERSION = 1


class CameraFileError(ValueError):
    """OBS.json or CAMERAS.json is malformed; the message says where."""


# -- small validators ----------------------------------------------------------------------------


def _number(value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise CameraFileError(f"{where}: expected a finite number, got {value!r}")
    return float(value)


def _vector(value: Any, n: int, where: str) -> list[float]:
    if not isinstance(value, list) or len(value) != n:
        raise CameraFileError(f"{where}: expected a list of {n} numbers, got {value!r}")
    return [_number(v, f"{where}[{i}]") for i, v in enumerate(value)]


def _matrix(value: Any, rows: int, cols: int, where: str) -> FloatArray:
    if not isinstance(value, list) or len(value) != rows:
        raise CameraFileError(f"{where}: expected {rows} rows of {cols} numbers")
    return np.array([_vector(r, cols, f"{where}[{i}]") for i, r in enumerate(value)])


def _object(value: Any, where: str) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise CameraFileError(f"{where}: expected an object, got {type(value).__name__}")
    return value


def _list(value: Any, where: str) -> list[Any]:
    if not isinstance(value, list):
        raise CameraFileError(f"{where}: expected a list, got {type(value).__name__}")
    return value


def _field(obj: dict[str, Any], key: str, where: str) -> Any:
    if key not in obj:
        raise CameraFileError(f"{where}: missing field {key!r}")
    return obj[key]


def _camera_id(value: Any, where: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise CameraFileError(f"{where}.id: expected a non-negative integer, got {value!r}")
    return value


def _image_size(value: Any, where: str) -> tuple[int, int]:
    if (
        not isinstance(value, list)
        or len(value) != 2
        or not all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in value)
    ):
        raise CameraFileError(f"{where}: expected [width, height] positive integers, got {value!r}")
    return (value[0], value[1])


def _camera_objects(root: dict[str, Any], name: str) -> Iterator[tuple[int, dict[str, Any], str]]:
    """The `cameras` list of either file: (id, object, where-prefix), ids unique."""
    seen: set[int] = set()
    for i, c in enumerate(_list(_field(root, "cameras", name), f"{name}: cameras")):
        where = f"{name}: cameras[{i}]"
        co = _object(c, where)
        cid = _camera_id(_field(co, "id", where), where)
        where = f"{where} (id {cid})"
        if cid in seen:
            raise CameraFileError(f"{where}: camera id {cid} appears twice")
        seen.add(cid)
        yield cid, co, where


def _read_json(path: Path, name: str) -> Any:
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise CameraFileError(f"{name}: cannot read: {exc.strerror or exc}") from exc
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise CameraFileError(
            f"{name}: not valid JSON at line {exc.lineno} column {exc.colno}: {exc.msg}"
        ) from exc


# -- OBS.json ------------------------------------------------------------------------------------


def _intrinsics(value: Any, where: str) -> Intrinsics:
    obj = _object(value, where)
    fc = _vector(_field(obj, "fc", where), 2, f"{where}.fc")
    if fc[0] <= 0 or fc[1] <= 0:
        raise CameraFileError(f"{where}.fc: focal lengths must be positive, got {fc}")
    cc = _vector(_field(obj, "cc", where), 2, f"{where}.cc")
    alpha = _number(obj.get("alpha_c", 0.0), f"{where}.alpha_c")
    kc = _vector(obj.get("kc", [0.0] * 5), 5, f"{where}.kc")
    return Intrinsics((fc[0], fc[1]), (cc[0], cc[1]), alpha, (kc[0], kc[1], kc[2], kc[3], kc[4]))


def parse_observations(data: Any, name: str = "OBS.json") -> list[CameraObservations]:
    """Validate a parsed OBS.json document and gather each camera's board points.

    A pixel entry may be null for a board point the camera did not see."""
    root = _object(data, name)
    boards: dict[str, FloatArray] = {}
    for i, b in enumerate(_list(_field(root, "boards", name), f"{name}: boards")):
        where = f"{name}: boards[{i}]"
        bo = _object(b, where)
        bname = _field(bo, "name", where)
        if not isinstance(bname, str) or not bname:
            raise CameraFileError(f"{where}.name: expected a non-empty string, got {bname!r}")
        if bname in boards:
            raise CameraFileError(f"{where}.name: board {bname!r} is defined twice")
        pts = _list(_field(bo, "points", where), f"{where}.points")
        if not pts:
            raise CameraFileError(f"{where}.points: board {bname!r} has no points")
        boards[bname] = np.array([_vector(p, 3, f"{where}.points[{j}]") for j, p in enumerate(pts)])
    out: list[CameraObservations] = []
    for cid, co, where in _camera_objects(root, name):
        size = _image_size(_field(co, "image_size", where), f"{where}.image_size")
        intr = None
        if co.get("intrinsics") is not None:
            intr = _intrinsics(co["intrinsics"], f"{where}.intrinsics")
        world: list[FloatArray] = []
        pixels: list[list[float]] = []
        names: list[str] = []
        for j, o in enumerate(_list(_field(co, "observations", where), f"{where}.observations")):
            ow = f"{where}.observations[{j}]"
            oo = _object(o, ow)
            bname = _field(oo, "board", ow)
            if bname not in boards:
                raise CameraFileError(f"{ow}.board: no board named {bname!r}")
            pix = _list(_field(oo, "pixels", ow), f"{ow}.pixels")
            bpts = boards[bname]
            if len(pix) != len(bpts):
                raise CameraFileError(
                    f"{ow}.pixels: {len(pix)} entries but board {bname!r} has {len(bpts)} points"
                )
            for k, p in enumerate(pix):
                if p is None:
                    continue
                uv = _vector(p, 2, f"{ow}.pixels[{k}]")
                world.append(bpts[k])
                pixels.append(uv)
                names.append(bname)
        out.append(
            CameraObservations(
                camera_id=cid,
                image_size=size,
                world=np.array(world).reshape(-1, 3),
                pixels=np.array(pixels).reshape(-1, 2),
                boards=tuple(names),
                intrinsics=intr,
            )
        )
    return out


def read_observations(path: str | Path) -> list[CameraObservations]:
    p = Path(path)
    return parse_observations(_read_json(p, p.name), p.name)


# -- CAMERAS.json --------------------------------------------------------------------------------


def _rows(a: FloatArray) -> list[Any]:
    out: list[Any] = np.asarray(a, dtype=np.float64).tolist()
    return out


def camera_entry(cal: CameraCalibration) -> dict[str, Any]:
    """One camera's CAMERAS.json object."""
    cam = cal.camera
    kn = {} if cam.Kn is None else {"Kn": _rows(cam.Kn)}
    return {
        "id": cal.camera_id,
        "image_size": list(cam.image_size) if cam.image_size else None,
        "P": _rows(cam.P),
        "K": _rows(cam.K),
        "kc": list(cam.kc),
        "R": _rows(cam.R),
        "t": _rows(cam.t),
        **kn,
        "center": _rows(cam.center),
        "viewing_direction": _rows(cam.viewing_direction),
        "rms_px": cal.rms_px,
        "world_error_mm": cal.world_error_mm,
        "n_points": cal.n_points,
        "boards": list(cal.boards),
        "method": cal.method,
        "warnings": list(cal.warnings),
    }


def cameras_document(calibrations: Mapping[int, CameraCalibration]) -> dict[str, Any]:
    return {
        "format": CAMERAS_FORMAT,
        "version": CAMERAS_VERSION,
        "cameras": [camera_entry(calibrations[k]) for k in sorted(calibrations)],
    }


def format_cameras_document(doc: dict[str, Any]) -> str:
    """JSON with one line per camera field, so that matrices stay readable rows."""
    lines = ["{"]
    for key in ("format", "version"):
        lines.append(f"  {json.dumps(key)}: {json.dumps(doc[key])},")
    lines.append('  "cameras": [')
    for i, cam in enumerate(doc["cameras"]):
        fields = [f"      {json.dumps(k)}: {json.dumps(v)}" for k, v in cam.items()]
        lines.append(
            "    {\n"
            + ",\n".join(fields)
            + "\n    }"
            + ("," if i < len(doc["cameras"]) - 1 else "")
        )
    lines += ["  ]", "}", ""]
    return "\n".join(lines)


def write_cameras(path: str | Path, calibrations: Mapping[int, CameraCalibration]) -> None:
    """Write CAMERAS.json (atomically: a temporary file renamed over the target)."""
    p = Path(path)
    tmp = p.with_name(p.name + ".tmp")
    tmp.write_text(format_cameras_document(cameras_document(calibrations)), encoding="utf-8")
    tmp.replace(p)


def _camera_from_entry(co: dict[str, Any], cid: int, where: str) -> CameraModel:
    size = None
    if co.get("image_size") is not None:
        size = _image_size(co["image_size"], f"{where}.image_size")
    kc = _vector(co.get("kc", [0.0] * 5), 5, f"{where}.kc")
    P = _matrix(co["P"], 3, 4, f"{where}.P") if "P" in co else None
    if all(k in co for k in ("K", "R", "t")):
        K = _matrix(co["K"], 3, 3, f"{where}.K")
        R = _matrix(co["R"], 3, 3, f"{where}.R")
        t = np.array(_vector(co["t"], 3, f"{where}.t"))
        Kn = _matrix(co["Kn"], 3, 3, f"{where}.Kn") if "Kn" in co else None
        if Kn is not None and (np.any(Kn[[1, 2, 2], [0, 0, 1]] != 0) or Kn[2, 2] != 1):
            raise CameraFileError(f"{where}.Kn: expected [[a, b, c], [0, d, e], [0, 0, 1]]")
        if K[1, 0] != 0 or K[2, 0] != 0 or K[2, 1] != 0 or K[2, 2] != 1:
            raise CameraFileError(f"{where}.K: expected [[fx, s, cx], [0, fy, cy], [0, 0, 1]]")
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
            raise CameraFileError(f"{where}.R: not a rotation matrix")
        try:
            cam = CameraModel(
                (K[0, 0], K[1, 1]),
                (K[0, 2], K[1, 2]),
                K[0, 1] / K[0, 0],
                (kc[0], kc[1], kc[2], kc[3], kc[4]),
                R,
                t,
                size,
                Kn,
            )
        except ValueError as exc:
            raise CameraFileError(f"{where}.K: {exc}") from exc
        if P is not None:
            a = P / np.linalg.norm(P)
            b = cam.P / np.linalg.norm(cam.P)
            if min(np.linalg.norm(a - b), np.linalg.norm(a + b)) > 1e-6:
                raise CameraFileError(
                    f"{where}.P: is not K [R | t] (up to scale; K Kn [R | t] with Kn)"
                )
    elif P is not None:
        try:
            cam = CameraModel.from_projection_matrix(P, kc=kc, image_size=size)
        except (ValueError, np.linalg.LinAlgError) as exc:
            raise CameraFileError(f"{where}.P: cannot be decomposed: {exc}") from exc
    else:
        raise CameraFileError(f"{where}: needs K, R and t, or P")
    if "center" in co:
        c = np.array(_vector(co["center"], 3, f"{where}.center"))
        if np.linalg.norm(c - cam.center) > 1e-6 * (1.0 + float(np.linalg.norm(c))):
            raise CameraFileError(f"{where}.center: does not match R and t")
    return cam


def parse_cameras(data: Any, name: str = "CAMERAS.json") -> dict[int, CameraModel]:
    root = _object(data, name)
    fmt = root.get("format", CAMERAS_FORMAT)
    if fmt != CAMERAS_FORMAT:
        raise CameraFileError(f"{name}: format: expected {CAMERAS_FORMAT!r}, got {fmt!r}")
    version = root.get("version", CAMERAS_VERSION)
    if version != CAMERAS_VERSION:
        raise CameraFileError(f"{name}: version: expected {CAMERAS_VERSION}, got {version!r}")
    out: dict[int, CameraModel] = {}
    for cid, co, where in _camera_objects(root, name):
        out[cid] = _camera_from_entry(co, cid, where)
    return out


def load_cameras(path: str | Path) -> dict[int, CameraModel]:
    """Read and validate CAMERAS.json -> {camera id: CameraModel}."""
    p = Path(path)
    return parse_cameras(_read_json(p, p.name), p.name)
