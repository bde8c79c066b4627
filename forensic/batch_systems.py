"""The discretised systems of a batch (:mod:`forensic.batch`): configurations numbered once.

A *configuration* is the mode each follower runs and whether its V2V term uses the true
``u_{i-1}``; :func:`_configurations` numbers the distinct ones of a batch and discretises
each once (exact zero-order hold, :func:`forensic.model.discretize`), through a per-process
cache shared by later chunks. Impaired runs also need the discretised input matrix of the
measurement errors per mode set (:func:`_error_system`) and its per-step product
(:func:`_error_step`).
"""

from __future__ import annotations

import json

import numpy as np

from forensic.impairment_draws import control_error_matrix
from forensic.model import PlatoonModel, discretize
from forensic.simulator import _system

#: Above this many configurations in one step, runs are advanced with their own stacked
#: matrices instead of one product per configuration.
_MAX_GROUPS = 4

#: Discretised platoon systems of this process, by (model, step, configuration key): runs
#: of later chunks reuse them (each is (2+4n)^2 + (2+4n)(2+3n) floats, 30 KB for n = 11).
_DISCRETE_CACHE: dict[tuple[str, float, bytes], tuple[np.ndarray, np.ndarray]] = {}
_DISCRETE_CACHE_SIZE = 4096
_ERROR_CACHE: dict[tuple, np.ndarray] = {}


def _configurations(model: PlatoonModel, mode_rx: np.ndarray, link: np.ndarray, dt_s: float
                    ) -> tuple[np.ndarray, list[tuple[np.ndarray, np.ndarray]]]:
    """Number the distinct configurations of a batch and discretise each once.

    Args:
        model: the platoon model.
        mode_rx: (B, K, n) mode run by each follower.
        link: (B, K, n) the V2V term uses the true predecessor control.
        dt_s: step in s.

    Returns:
        ``(cfg_id, systems)``: (B, K) configuration index per run and step, and
        ``systems[j] = (Ad, Bd)`` of shapes (2+4n, 2+4n), (2+4n, 2+3n).
    """
    B, K, n = mode_rx.shape
    model_key = (json.dumps(model.to_json(), sort_keys=True), float(dt_s))
    keys = np.concatenate([mode_rx.astype(np.int16), link.astype(np.int16)], axis=2)
    flat = np.ascontiguousarray(keys.reshape(B * K, 2 * n))
    # Configurations change rarely: compare each row with the previous one and only hash
    # the rows where the key changes.
    change = np.ones(B * K, dtype=bool)
    change[1:] = np.any(flat[1:] != flat[:-1], axis=1)
    starts = np.nonzero(change)[0]
    index: dict[bytes, int] = {}
    systems: list[tuple[np.ndarray, np.ndarray]] = []
    seg_id = np.empty(starts.size, dtype=np.int64)
    for j, s in enumerate(starts):
        row = flat[s]
        key = row.tobytes()
        g = index.get(key)
        if g is None:
            cached = _DISCRETE_CACHE.get((*model_key, key))
            if cached is None:
                modes = tuple(int(m) for m in row[:n])
                links = tuple(int(v) for v in row[n:])
                A, Bm = _system(model, modes, links)
                cached = discretize(A, Bm, dt_s)
                if len(_DISCRETE_CACHE) < _DISCRETE_CACHE_SIZE:
                    _DISCRETE_CACHE[(*model_key, key)] = cached
            systems.append(cached)
            g = index[key] = len(systems) - 1
        seg_id[j] = g
    cfg_id = np.repeat(seg_id, np.diff(np.append(starts, B * K))).reshape(B, K)
    return cfg_id, systems


def _config_modes(mode_rx: np.ndarray, cfg_id: np.ndarray, count: int) -> list[tuple[int, ...]]:
    """The follower modes of each numbered configuration (its first occurrence)."""
    flat = cfg_id.ravel()
    _, first = np.unique(flat, return_index=True)
    rows = mode_rx.reshape(-1, mode_rx.shape[2])
    out: list[tuple[int, ...]] = [()] * count
    for g, f in zip(np.unique(flat), first, strict=True):
        out[int(g)] = tuple(int(m) for m in rows[f])
    return out


def _error_system(model: PlatoonModel, modes: tuple[int, ...], dt_s: float) -> np.ndarray:
    """Discretised input matrix of the measurement errors (2+4n, 2+3n) for these modes,
    with all V2V links exogenous (impaired runs)."""
    key = (json.dumps(model.to_json(), sort_keys=True), float(dt_s), "E", modes)
    cached = _ERROR_CACHE.get(key)
    if cached is None:
        A, _ = _system(model, modes, (0,) * len(modes))
        cached = discretize(A, control_error_matrix(model, modes), dt_s)[1]
        if len(_ERROR_CACHE) < _DISCRETE_CACHE_SIZE:
            _ERROR_CACHE[key] = cached
    return cached


def _error_step(E_all: np.ndarray, ids: np.ndarray, m: np.ndarray) -> np.ndarray:
    """State increment ``Ed m`` of every run for one step: (B, 2+4n)."""
    uniq = np.unique(ids)
    if uniq.size == 1:
        return m @ E_all[int(uniq[0])].T
    if uniq.size <= _MAX_GROUPS:
        out = np.empty((m.shape[0], E_all.shape[1]))
        for g in uniq:
            sel = ids == g
            out[sel] = m[sel] @ E_all[int(g)].T
        return out
    return np.einsum("bij,bj->bi", E_all[ids], m)
