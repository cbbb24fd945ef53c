"""The wire messages of DP-CSAS over a network, and their msgpack codec.

DP-CSAS (Liu et al. 2015; the iteration is in :mod:`mpccsas.dpcsas`) run by separate nodes needs
five messages per run and three per iteration (see :mod:`mpccsas.dpcsas_machines` for who sends
what when):

========  ======================  =====================================================
type      from -> to              fields (wire key)
========  ======================  =====================================================
start     base -> all             run ``r``, step size ``mu``
speed     vehicle -> its hearers  run, iteration ``k``, sender ``from``, its speed ``s``
deriv     vehicle -> base         run, k, sender, ``d`` = f_i'(s_i(k)), judge flag ``ok``
grad      base -> all             run, k, ``g`` = sum_i f_i'(s_i(k))
stop      base -> all             run, k (= iterations done), ``conv``, ``why``, ``wall``
                                  (s), ``grads`` and ``derivs`` (counts), iteration
                                  ``p50``/``p99`` (ms)
final     vehicle -> launcher     run, k, sender, final speed, ``ns``/``nd`` (speeds and
                                  derivatives it put)
========  ======================  =====================================================

Every frame is one msgpack map ``{"v": DP_VERSION, "t": type, ...}`` with exactly the keys of
its type; decoding checks exact types (a bool is not an int, an int is not a float), finite
floats and valid ids, under msgpack container limits, and raises :class:`CodecError` for
anything else. There is no cryptography here: the baseline is measured as the paper runs it,
in the clear; a well-formed forged frame is therefore accepted like a genuine one (README).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import msgpack

from mpccsas.codec import Limits, show, unpack_limited
from mpccsas.errors import CodecError
from mpccsas.messages import valid_id

__all__ = [
    "DP_VERSION",
    "MAX_DP_FRAME",
    "DpDeriv",
    "DpFinal",
    "DpGrad",
    "DpMessage",
    "DpSpeed",
    "DpStart",
    "DpStop",
    "decode",
    "encode",
]

DP_VERSION = 1
MAX_DP_FRAME = 512
"""No DP-CSAS frame is larger (the largest, a stop, is ~150 bytes)."""
MAX_ITER = 2**31 - 1
MAX_REASON = 64
_LIMITS = Limits(max_bin_len=0, max_str_len=MAX_REASON, max_array_len=0, max_map_len=12)


def _check_run(run: int) -> None:
    if type(run) is not int or not 0 <= run < 2**63:
        raise ValueError(f"run: expected an int in [0, 2^63), got {show(run)}")


def _check_k(k: int) -> None:
    if type(k) is not int or not 0 <= k <= MAX_ITER:
        raise ValueError(f"k: expected an int in [0, {MAX_ITER}], got {show(k)}")


def _check_float(name: str, value: float) -> None:
    if type(value) is not float or not math.isfinite(value):
        raise ValueError(f"{name}: expected a finite float, got {show(value)}")


def _check_id(value: str) -> None:
    if not valid_id(value):
        raise ValueError(f"sender: not a node id: {show(value)}")


def _check_count(name: str, value: int) -> None:
    if type(value) is not int or not 0 <= value < 2**63:
        raise ValueError(f"{name}: expected a non-negative int, got {show(value)}")


@dataclass(frozen=True, slots=True)
class DpStart:
    """The base starts run ``run`` with step size ``mu`` (every vehicle restarts from its s0)."""

    run: int
    mu: float

    def __post_init__(self) -> None:
        _check_run(self.run)
        _check_float("mu", self.mu)
        if not self.mu > 0.0:
            raise ValueError(f"mu: must be > 0, got {self.mu}")


@dataclass(frozen=True, slots=True)
class DpSpeed:
    """``sender``'s speed s_i(k), for the vehicles that hear it (their consensus step)."""

    run: int
    k: int
    sender: str
    speed: float

    def __post_init__(self) -> None:
        _check_run(self.run)
        _check_k(self.k)
        _check_id(self.sender)
        _check_float("speed", self.speed)


@dataclass(frozen=True, slots=True)
class DpDeriv:
    """``sender``'s derivative f_i'(s_i(k)) for the base's sum; ``in_band`` is the judge's flag
    (s_i(k) within the band round the launcher's optimum; always False without a judge)."""

    run: int
    k: int
    sender: str
    deriv: float
    in_band: bool

    def __post_init__(self) -> None:
        _check_run(self.run)
        _check_k(self.k)
        _check_id(self.sender)
        _check_float("deriv", self.deriv)
        if type(self.in_band) is not bool:
            raise ValueError(f"in_band: expected a bool, got {show(self.in_band)}")


@dataclass(frozen=True, slots=True)
class DpGrad:
    """The base's feedback for iteration ``k``: ``total`` = sum_i f_i'(s_i(k))."""

    run: int
    k: int
    total: float

    def __post_init__(self) -> None:
        _check_run(self.run)
        _check_k(self.k)
        _check_float("total", self.total)


@dataclass(frozen=True, slots=True)
class DpStop:
    """The base ends run ``run`` after ``k`` iterations: ``converged`` (every vehicle in the
    judge's band at s(k)) or not, and why; ``wall_s`` from the start to that decision; what the
    base put (``grads``) and took in (``derivs``); the iteration time's p50 and p99 in ms."""

    run: int
    k: int
    converged: bool
    reason: str
    wall_s: float
    grads: int
    derivs: int
    p50_ms: float
    p99_ms: float

    def __post_init__(self) -> None:
        _check_run(self.run)
        _check_k(self.k)
        if type(self.converged) is not bool:
            raise ValueError(f"converged: expected a bool, got {show(self.converged)}")
        if type(self.reason) is not str or len(self.reason) > MAX_REASON:
            raise ValueError(f"reason: expected a string of at most {MAX_REASON} characters")
        for name in ("wall_s", "p50_ms", "p99_ms"):
            _check_float(name, getattr(self, name))
        _check_count("grads", self.grads)
        _check_count("derivs", self.derivs)


@dataclass(frozen=True, slots=True)
class DpFinal:
    """``sender``'s advice at the end of a run (its s_i(k)) and what it put during the run."""

    run: int
    k: int
    sender: str
    speed: float
    speeds_sent: int
    derivs_sent: int

    def __post_init__(self) -> None:
        _check_run(self.run)
        _check_k(self.k)
        _check_id(self.sender)
        _check_float("speed", self.speed)
        _check_count("speeds_sent", self.speeds_sent)
        _check_count("derivs_sent", self.derivs_sent)


DpMessage = DpStart | DpSpeed | DpDeriv | DpGrad | DpStop | DpFinal

# type tag -> (class, wire key -> field name), in field order
_SCHEMA: dict[str, tuple[type, dict[str, str]]] = {
    "start": (DpStart, {"r": "run", "mu": "mu"}),
    "speed": (DpSpeed, {"r": "run", "k": "k", "from": "sender", "s": "speed"}),
    "deriv": (DpDeriv, {"r": "run", "k": "k", "from": "sender", "d": "deriv", "ok": "in_band"}),
    "grad": (DpGrad, {"r": "run", "k": "k", "g": "total"}),
    "stop": (DpStop, {"r": "run", "k": "k", "conv": "converged", "why": "reason", "wall": "wall_s",
                      "grads": "grads", "derivs": "derivs", "p50": "p50_ms", "p99": "p99_ms"}),
    "final": (DpFinal, {"r": "run", "k": "k", "from": "sender", "s": "speed", "ns": "speeds_sent",
                        "nd": "derivs_sent"}),
}  # fmt: skip
_TAG = {cls: tag for tag, (cls, _) in _SCHEMA.items()}


def encode(message: DpMessage) -> bytes:
    """The frame of ``message`` (at most :data:`MAX_DP_FRAME` bytes)."""
    tag = _TAG[type(message)]
    obj: dict[str, Any] = {"v": DP_VERSION, "t": tag}
    for wire, name in _SCHEMA[tag][1].items():
        obj[wire] = getattr(message, name)
    return msgpack.packb(obj, use_bin_type=True)  # type: ignore[no-any-return]


def decode(data: bytes) -> DpMessage:
    """The message in ``data``.

    Raises:
        CodecError: larger than :data:`MAX_DP_FRAME`, not msgpack, not a map of exactly one
            type's keys, another protocol version, or a field of the wrong type or range.
    """
    if type(data) in (bytes, bytearray) and len(data) > MAX_DP_FRAME:
        raise CodecError(f"dpcsas frame: {len(data)} bytes exceeds the {MAX_DP_FRAME}-byte limit")
    obj = unpack_limited(data, "dpcsas frame", _LIMITS)
    if type(obj) is not dict:
        raise CodecError(f"dpcsas frame: expected a map, got {type(obj).__name__}")
    tag = obj.get("t")
    if type(tag) is not str or tag not in _SCHEMA:
        raise CodecError(f"dpcsas frame: unknown type {show(tag)}")
    version = obj.get("v")
    if type(version) is not int or version != DP_VERSION:
        raise CodecError(f"dpcsas {tag}: protocol version {show(version)}, expected {DP_VERSION}")
    cls, fields = _SCHEMA[tag]
    if len(obj) != len(fields) + 2 or any(key not in obj for key in fields):
        missing = sorted(key for key in fields if key not in obj)
        raise CodecError(f"dpcsas {tag}: wrong keys ({len(obj)} given, missing {missing})")
    try:
        message: DpMessage = cls(**{name: obj[wire] for wire, name in fields.items()})
    except ValueError as exc:
        raise CodecError(f"dpcsas {tag}: {show(str(exc), 120)}") from exc
    return message
