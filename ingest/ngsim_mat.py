"""NGSIM I-80 five-car platoon MATLAB files -> platoon trace (``--format ngsim-mat``).

The files (``lane_{1..4}.mat``, facts in ``docs/ingest.md``) are MATLAB 5 MAT-files holding
one variable ``data2save``: an n x 1 cell (n = 5), each cell an N x 3 double array
``[v_Vel m/s, v_Acc m/s^2, Space_Headway m]`` at 10 Hz (NGSIM feet values already times
0.3048). Cell 1 is the rear car, cell n the leader. The file holds no times, no vehicle ids
and no vehicle lengths.

Mapping: trace vehicle 0 = cell n (leader) ... vehicle n-1 = cell 1 (rear); ``t_ns`` from 0
at 100 ms steps (frame index times 100 ms); ``speed_mps`` and ``accel_mps2`` as given
(NGSIM's ``v_Acc``, which NGSIM clips at +-11.2 ft/s^2 = +-3.41376 m/s^2); the leader's
``pos_m`` by the trapezoidal rule from 0 m, each follower's front bumper placed
``Space_Headway`` behind its predecessor's front bumper. ``Space_Headway`` is front to
front, while the trace's ``gap_m`` is rear bumper to front bumper; without a vehicle length
in the file, ``gap_m = Space_Headway - vehicle_length_m`` with the option
``vehicle_length_m`` (``IngestOptions.extra``) defaulting to 0 m, i.e. front to front as
given, and a warning in the trace metadata saying so. The leader's own headway (to a car
outside the platoon) is not used.

Vehicle ids are positional: ``lane{k}-veh{j}`` (``k`` from a ``lane_{k}.mat`` file name,
else the file stem; ``j`` the platoon index, 0 = leader).
"""

from __future__ import annotations

import re
import struct
import zlib
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl

from forensic.errors import IngestError
from forensic.provenance import input_record
from forensic.trace import Trace, conform, new_metadata
from forensic.trace_values import NS_PER_S
from ingest.accounting import RowAccount
from ingest.epa import derive
from ingest.registry import Ingester, IngestOptions, register

PRODUCER = "ingest.ngsim_mat"
#: The MAT-file v5 text header starts with this.
MAT5_MAGIC = b"MATLAB 5.0 MAT-file"
#: The variable holding the platoon.
VARIABLE = "data2save"
#: NGSIM frame period, ns (10 Hz).
FRAME_NS = 100_000_000
#: Columns of each cell.
CELL_COLUMNS: tuple[str, ...] = ("v_Vel m/s", "v_Acc m/s^2", "Space_Headway m")
#: Plausible ranges (the trace contract's): speed m/s, acceleration m/s^2, headway m.
SPEED_RANGE = (0.0, 100.0)
ACCEL_RANGE = (-50.0, 50.0)
HEADWAY_RANGE = (0.0, 20000.0)
#: MAT-file v5 data types used by the sniffer.
_MI_MATRIX = 14
_MI_COMPRESSED = 15
_LANE = re.compile(r"^lane_?(\d+)$", re.IGNORECASE)


def sniff_mat(head: bytes) -> bool:
    """Whether the first bytes are a MAT-file v5 whose first variable is ``data2save``.

    Reads the 128-byte header, then the first data element's tag; a compressed element is
    inflated only as far as its first 512 bytes (the array name comes early).
    """
    if not head.startswith(MAT5_MAGIC) or len(head) < 136:
        return False
    endian = head[126:128]
    if endian not in (b"IM", b"MI"):
        return False
    fmt = "<II" if endian == b"IM" else ">II"
    dtype, size = struct.unpack(fmt, head[128:136])
    body = head[136:136 + size]
    if dtype == _MI_COMPRESSED:
        try:
            body = zlib.decompressobj().decompress(body, 512)
        except zlib.error:
            return False
    elif dtype != _MI_MATRIX:
        return False
    return VARIABLE.encode() in body[:512]


def _ids_prefix(path: Path) -> str:
    """``lane{k}`` for a ``lane_{k}.mat`` file, else the file stem."""
    m = _LANE.match(path.stem)
    return f"lane{int(m.group(1))}" if m else re.sub(r"[^A-Za-z0-9_.-]+", "_", path.stem)


def _load_cells(path: Path) -> list[np.ndarray]:
    """The cells of ``data2save`` as float arrays, cell 1 first.

    Raises:
        IngestError: unreadable or corrupt MAT-file, no ``data2save``, or a cell that is not
            an N x 3 numeric array of the same N as the others.
    """
    import scipy.io

    try:
        mat = scipy.io.loadmat(str(path), variable_names=[VARIABLE])
    except FileNotFoundError:
        raise IngestError(f"{path}: no such file") from None
    except Exception as err:  # scipy raises many types on damaged files
        raise IngestError(f"{path}: not a readable MATLAB 5 MAT-file ({type(err).__name__}: {err})") from None
    if VARIABLE not in mat:
        names = sorted(k for k in mat if not k.startswith("__"))
        raise IngestError(f"{path}: no variable {VARIABLE!r} (found {names or 'none'})")
    cell = mat[VARIABLE]
    if not isinstance(cell, np.ndarray) or cell.dtype != object or cell.ndim != 2 or 1 not in cell.shape:
        raise IngestError(f"{path}: variable {VARIABLE}: expected an n x 1 cell array, got "
                          f"{getattr(cell, 'dtype', type(cell))} {getattr(cell, 'shape', '')}")
    items = list(cell.reshape(-1))
    if len(items) < 2:
        raise IngestError(f"{path}: variable {VARIABLE}: {len(items)} cell(s), a platoon needs at least 2")
    out = []
    for i, item in enumerate(items, start=1):
        arr = np.asarray(item)
        if arr.ndim != 2 or arr.shape[1] != 3 or not np.issubdtype(arr.dtype, np.number):
            raise IngestError(f"{path}: {VARIABLE}{{{i}}}: expected an N x 3 numeric array "
                              f"[{', '.join(CELL_COLUMNS)}], got {arr.dtype} {arr.shape}")
        if out and arr.shape[0] != out[0].shape[0]:
            raise IngestError(f"{path}: {VARIABLE}{{{i}}}: {arr.shape[0]} rows, but {VARIABLE}{{1}} has "
                              f"{out[0].shape[0]} (the cars of a platoon share frames)")
        out.append(arr.astype(np.float64))
    if out[0].shape[0] < 2:
        raise IngestError(f"{path}: {VARIABLE}{{1}}: {out[0].shape[0]} frames, a drive needs at least 2")
    return out


def _validate(path: Path, cells: list[np.ndarray], account: RowAccount) -> np.ndarray:
    """Check every (car, frame) row; returns a boolean (n_cells, N) mask of valid rows.

    Reasons: ``nan`` (a NaN cell), ``impossible_value`` (infinite, or speed, acceleration or
    a follower's headway outside the plausible ranges). The leader's headway is not checked.
    """
    n = len(cells)
    valid = np.ones((n, cells[0].shape[0]), dtype=bool)
    for i, arr in enumerate(cells):
        is_leader = i == n - 1
        used = arr[:, :2] if is_leader else arr
        nan = np.isnan(used).any(axis=1)
        v, a, h = arr[:, 0], arr[:, 1], arr[:, 2]
        with np.errstate(invalid="ignore"):
            bad = ~np.isfinite(used).all(axis=1) | (v < SPEED_RANGE[0]) | (v > SPEED_RANGE[1])
            bad |= (a < ACCEL_RANGE[0]) | (a > ACCEL_RANGE[1])
            if not is_leader:
                bad |= (h <= HEADWAY_RANGE[0]) | (h > HEADWAY_RANGE[1])
        bad &= ~nan
        for reason, mask, what in (("nan", nan, "NaN cell"),
                                   ("impossible_value", bad, "impossible value (expected speed 0..100 m/s, "
                                    "acceleration -50..50 m/s^2, follower headway 0..20000 m)")):
            if mask.any():
                first = int(np.argmax(mask))
                account.reject(reason, int(mask.sum()), f"{VARIABLE}{{{i + 1}}} row {first + 1}",
                               f"{what}: {arr[first].tolist()}")
        valid[i] = ~(nan | bad)
    return valid


class NgsimMatIngester(Ingester):
    """NGSIM I-80 five-car platoons as MATLAB 5 files (``data2save`` cell)."""

    name = "ngsim-mat"
    description = "NGSIM I-80 platoon MAT-files (data2save: cells [v_Vel, v_Acc, Space_Headway], rear car first)"

    def sniff(self, path: Path, head: bytes) -> bool:
        return bool(head) and sniff_mat(head)

    def ingest(self, paths: Sequence[Path], options: IngestOptions) -> Trace:
        """Read one platoon file into a trace (vehicle 0 = leader = the last cell).

        Raises:
            IngestError: unreadable or corrupt file, unexpected structure, a negative
                ``vehicle_length_m``, fewer than two complete frames, or damage under ``strict``.
        """
        if len(paths) != 1:
            raise IngestError(f"ngsim-mat: ingest one platoon file at a time (got {len(paths)})")
        options.refuse_selection("ngsim-mat: the file is one platoon")
        path = Path(paths[0])
        length_m = float(options.extra.get("vehicle_length_m", 0.0))
        if not np.isfinite(length_m) or length_m < 0:
            raise IngestError(f"{path}: option vehicle_length_m={length_m}: expected a length >= 0 m")
        cells = _load_cells(path)
        n, frames = len(cells), cells[0].shape[0]
        account = RowAccount(str(path))
        account.read = n * frames
        valid = _validate(path, cells, account)
        complete = valid.all(axis=0)
        partial = int((valid & ~complete).sum())
        if partial:
            first = int(np.argmax(~complete))
            account.reject("outside_platoon_frames", partial, f"frame {first + 1}",
                           "valid rows of frames where another car's row is damaged (the platoon's "
                           "positions chain through every car)")
        keep = np.flatnonzero(complete)
        if keep.size < 2:
            raise IngestError(f"{path}: {VARIABLE}: {keep.size} frames with all {n} cars valid, a drive "
                              f"needs at least 2 (rejected {dict(account.rejected)})")
        t_ns = keep.astype(np.int64) * FRAME_NS
        prefix = _ids_prefix(path)
        ids = [f"{prefix}-veh{j}" for j in range(n)]
        parts = []
        pos = np.zeros(keep.size)
        for j in range(n):
            arr = cells[n - 1 - j][keep]
            if j == 0:
                _, pos = derive(t_ns / NS_PER_S, arr[:, 0])
                gap = np.full(keep.size, np.nan)
            else:
                pos = pos - arr[:, 2]
                gap = arr[:, 2] - length_m
            parts.append(pl.DataFrame({
                "t_ns": t_ns, "vehicle": np.full(keep.size, j, dtype=np.int16),
                "vehicle_id": [ids[j]] * keep.size, "pos_m": pos.copy(),
                "speed_mps": arr[:, 0], "accel_mps2": arr[:, 1], "gap_m": gap,
            }).with_columns(pl.col("gap_m").fill_nan(None)))
        frame = conform(pl.concat(parts))
        if length_m == 0.0:
            account.warn(frame.height - keep.size, f"{VARIABLE}{{1..{n - 1}}} column 3",
                         "gap_m is NGSIM Space_Headway as given, front bumper to front bumper (the file has "
                         "no vehicle length; the trace convention is rear bumper to front bumper, so gaps "
                         "are one vehicle length too long); set vehicle_length_m to subtract a length")
        else:
            account.warn(frame.height - keep.size, f"{VARIABLE}{{1..{n - 1}}} column 3",
                         f"gap_m is NGSIM Space_Headway minus an assumed uniform vehicle length of "
                         f"{length_m:g} m (the file has no vehicle lengths)")
        account.kept = frame.height
        account.check(options.strict, options.name("strict"))
        record = input_record(path, PRODUCER, {**options.to_json(), "vehicle_length_m": length_m})
        record["rows"] = account.rows_json()
        record["platoon"] = _summary(cells, n, frames, keep, length_m)
        record["integrity"] = ["MAT-files carry no checksums; the sha256 is of the file as ingested"]
        meta = new_metadata(ids, None, [record], account.warnings)
        return Trace(frame, meta)


def _summary(cells: list[np.ndarray], n: int, frames: int, keep: np.ndarray, length_m: float) -> dict[str, Any]:
    """What the provenance record says about the platoon and the derivation."""
    return {
        "cells": n, "frames": frames, "frames_kept": int(keep.size), "rate_hz": 10,
        "cell_order": "cell 1 = rear car ... cell n = leader; trace vehicle j = cell n - j",
        "gap_reference": "front-to-front (Space_Headway as given)" if length_m == 0.0
        else f"Space_Headway - {length_m:g} m",
        "vehicle_length_m": length_m,
        "position_method": "leader: trapezoidal integration of v_Vel from 0 m; followers: predecessor's "
                           "pos_m - Space_Headway",
        "accel_source": "v_Acc as given (NGSIM clips at +-3.41376 m/s^2)",
    }


register(NgsimMatIngester())
