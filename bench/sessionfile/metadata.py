"""Metadata records of a session file (MCAP metadata maps: str -> str): conversions shared by
the writer, the readers and the tools that write session files of their own."""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from typing import Any

import protocol as p
from bench.telemetry import Scaling

__all__ = [
    "config_metadata",
    "enum_name",
    "ident_metadata",
    "metadata_strings",
    "scaling_from_metadata",
    "scaling_metadata",
]


def metadata_strings(data: Mapping[str, Any]) -> dict[str, str]:
    """An MCAP metadata map (str -> str): strings kept, booleans ``true``/``false``, numbers
    in their shortest exact form, anything else as JSON."""
    out: dict[str, str] = {}
    for key, value in data.items():
        if not isinstance(key, str):
            raise TypeError(f"metadata keys must be str, not {type(key).__name__} ({key!r})")
        if isinstance(value, str):
            out[key] = value
        elif isinstance(value, bool) or value is None:
            out[key] = json.dumps(value)
        elif isinstance(value, int):
            out[key] = str(int(value))  # IntEnum members as their number
        elif isinstance(value, float):
            out[key] = repr(float(value))
        else:
            out[key] = json.dumps(value, sort_keys=True, default=str)
    return out


def ident_metadata(ident: p.Ident) -> dict[str, str]:
    """The ``obc_ident`` metadata record: every IDENT field (bytes in hex), plus readable
    names. The one builder of it (the link engine's sessions and the test fixtures alike)."""
    data: dict[str, Any] = {
        name: value.hex() if isinstance(value, bytes) else value
        for name, value in ident._asdict().items()
    }
    data["firmware_name"] = ident.firmware_name
    data["firmware_version"] = ident.firmware_version
    data["protocol_version"] = f"{ident.proto_major}.{ident.proto_minor}"
    data["capability_names"] = ",".join(
        c.name for c in p.Capability if c.name and ident.capabilities & c
    )
    return metadata_strings(data)


def config_metadata(report: p.ConfigReport | None) -> dict[str, str]:
    """A ``config_start`` / ``config_end`` metadata record: the CONFIG_REPORT fields, the hash
    in the form results.json gives it (8 hex digits), readable names; ``unknown`` without a
    report. The one builder of it."""
    if report is None:
        return {"config_hash": "unknown"}
    data: dict[str, Any] = report._asdict()
    data["config_hash"] = f"{report.config_hash:08x}"
    data["controller_name"] = enum_name(p.ControllerKind, report.controller).lower()
    data["feedback_name"] = enum_name(p.FeedbackSource, report.feedback).lower()
    data["telemetry_profile_name"] = enum_name(p.TelemetryProfile, report.telemetry_profile).lower()
    return metadata_strings(data)


def scaling_metadata(scaling: Scaling) -> dict[str, str]:
    """The ``scaling`` metadata record (exact: floats in their repr)."""
    return metadata_strings(scaling.to_dict())


def scaling_from_metadata(metadata: Mapping[str, Mapping[str, str]]) -> Scaling | None:
    """The Scaling of a session from its ``scaling`` record, else from ``obc_ident``; None if
    it has neither. ValueError if the record is incomplete, or holds a value the conversions
    cannot use (a tick rate or encoder resolution that is not a positive whole number, a gear
    ratio of zero, anything not finite)."""
    scaling = _scaling_from_metadata(metadata)
    if scaling is not None:
        _check_usable(scaling)
    return scaling


# the OBC clock's ticks become ns by integer division: at most one tick per ns
_MAX_TICK_RATE_HZ = 1_000_000_000


def _check_usable(scaling: Scaling) -> None:
    problems = []
    if not 0 < scaling.tick_rate_hz <= _MAX_TICK_RATE_HZ:
        problems.append(f"tick_rate_hz = {scaling.tick_rate_hz} (must be 1 to 1e9)")
    if not scaling.encoder_counts_per_rev > 0:
        problems.append(f"encoder_counts_per_rev = {scaling.encoder_counts_per_rev} (must be > 0)")
    if not (math.isfinite(scaling.gear_ratio) and scaling.gear_ratio != 0):
        problems.append(f"gear_ratio = {scaling.gear_ratio!r} (must be finite, not 0)")
    for name in ("pot_deg_per_lsb", "load_nm_per_lsb", "max_current_a"):
        value = getattr(scaling, name)
        if not math.isfinite(value):
            problems.append(f"{name} = {value!r} (must be finite)")
    if problems:
        raise ValueError(f"scaling metadata unusable: {', '.join(problems)}")


def _scaling_from_metadata(metadata: Mapping[str, Mapping[str, str]]) -> Scaling | None:
    record = metadata.get("scaling")
    try:
        if record is not None:
            return Scaling(
                tick_rate_hz=int(record["tick_rate_hz"]),
                encoder_counts_per_rev=int(record["encoder_counts_per_rev"]),
                gear_ratio=float(record["gear_ratio"]),
                gear_model=int(record["gear_model"]),
                pot_deg_per_lsb=float(record["pot_deg_per_lsb"]),
                load_nm_per_lsb=float(record["load_nm_per_lsb"]),
                max_current_a=float(record["max_current_a"]),
            )
        ident = metadata.get("obc_ident")
        if ident is not None:
            return Scaling(
                tick_rate_hz=int(ident["tick_rate_hz"]),
                encoder_counts_per_rev=int(ident["encoder_counts_per_rev"]),
                gear_ratio=float(ident["gear_ratio"]),
                gear_model=int(ident["gear_model"]),
                pot_deg_per_lsb=float(ident["pot_deg_per_lsb"]),
                load_nm_per_lsb=float(ident["load_nm_per_lsb"]),
                max_current_a=int(ident["max_current_ma"]) / 1000.0,
            )
    except (KeyError, ValueError) as error:
        raise ValueError(f"scaling metadata is incomplete or malformed: {error!r}") from error
    return None


def enum_name(enum: Any, value: int) -> str:
    """The name of ``enum(value)``, or ``UNKNOWN_<value>`` for a value the enum does not have."""
    try:
        return str(enum(value).name)
    except ValueError:
        return f"UNKNOWN_{value}"
