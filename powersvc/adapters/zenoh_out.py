"""Zenoh output: per-vehicle publishers, queryables and liveliness token (schemas in docs/schema.md).

Key expressions, for vehicle ``<v>`` (MAVLink system id, or a log's name):

* ``powersvc/<v>/prediction`` - the prediction record (``powersvc/prediction/v1``), advanced publisher
  with a cache of the last sample so a late-joining ``AdvancedSubscriber`` with history gets it;
* ``powersvc/<v>/power`` - measured and model power, per rotor (``powersvc/power/v1``), same;
* ``powersvc/<v>/state`` - filter state and uncertainty (``powersvc/state/v1``), same, and a queryable
  answering ``get`` with the latest state;
* ``powersvc/<v>/pack_state`` - the learned pack state (``powersvc/pack_state/v2``), same, published at
  each save of it (docs/service.md "Pack state across restarts"); a standby instance subscribes to it
  (:class:`PackStateFeed`);
* ``powersvc/<v>/profile`` - queryable answering with the vehicle profile (``powersvc/profile/v1``);
* ``powersvc/<v>/alive`` - liveliness token, present while the service serves the vehicle (undeclared
  at shutdown, and when the vehicle is evicted after its last record, flagged ``gone``).

Every payload is UTF-8 JSON with encoding ``application/json;<schema>`` (``Encoding.APPLICATION_JSON
.with_schema(schema)``), and the record carries ``"schema"`` itself so a consumer that only sees bytes
(a storage, a log) still knows the version.

Compute is split from publish: the service computes a :class:`Prediction` and calls
``VehiclePublisher.publish(prediction)``; this module knows nothing about the engine.
"""
from __future__ import annotations

import dataclasses
import ipaddress
import json
import logging
import math
import threading
from dataclasses import dataclass
from typing import Any, Callable, Iterable, Mapping

import numpy as np
import zenoh
import zenoh.ext

from powersvc.config import MAX_VEHICLES_LIMIT, ZenohOptions
from powersvc.core.profile import Profile
from powersvc.estimation.pack_state import PACK_STATE_SCHEMA
from powersvc.prediction.record import POWER_SCHEMA, PREDICTION_SCHEMA, STATE_SCHEMA, Prediction

__all__ = [
    "CACHE_SAMPLES",
    "KEY_ROOT",
    "PROFILE_SCHEMA",
    "TOPICS",
    "ZENOH_DEFAULT_MODE",
    "ZENOH_DEFAULT_MULTICAST_SCOUTING",
    "PackStateFeed",
    "Received",
    "VehiclePublisher",
    "ZenohOutput",
    "ZenohOutputError",
    "alive_vehicles",
    "decode_sample",
    "dumps",
    "envelope",
    "exposure",
    "iter_keys",
    "json_encoding",
    "key",
    "open_session",
    "profile_record",
    "query",
    "schema_of_encoding",
    "subscribe",
    "to_jsonable",
    "vehicle_chunk",
    "warn_if_exposed",
    "watch_liveliness",
    "zenoh_config",
]

log = logging.getLogger(__name__)

KEY_ROOT = "powersvc"
PROFILE_SCHEMA = "powersvc/profile/v1"
TOPICS = ("prediction", "power", "state", "pack_state")
#: Samples each advanced publisher keeps for late joiners: the latest record is all a display needs.
CACHE_SAMPLES = 1
#: Characters Zenoh reserves in a key chunk (wildcards, separators, verbatim marker, selector syntax).
_KEY_RESERVED = set("/*$?#@")


class ZenohOutputError(RuntimeError):
    """The Zenoh session could not be configured or opened (bad endpoint, port in use, bad config file)."""


def vehicle_chunk(vehicle: str) -> str:
    """A vehicle id as one key-expression chunk; refuses ids that would change the key's meaning."""
    v = str(vehicle)
    if not v or any(c in _KEY_RESERVED for c in v) or v != v.strip():
        raise ValueError(f"vehicle id {vehicle!r} cannot be a Zenoh key chunk (no '/', '*', '$', '?', '#', '@')")
    return v


def key(vehicle: str, topic: str) -> str:
    return f"{KEY_ROOT}/{vehicle_chunk(vehicle)}/{topic}"


def json_encoding(schema: str) -> zenoh.Encoding:
    return zenoh.Encoding.APPLICATION_JSON.with_schema(schema)


# ------------------------------------------------------------------------------------------------
def zenoh_config(opts: ZenohOptions, *, need_timestamps: bool = True) -> zenoh.Config:
    """Build a ``zenoh.Config``: the -c file (or Zenoh defaults), then the flags on top, as z_pub does.

    ``timestamping`` is forced on when ``need_timestamps``: zenoh-ext's AdvancedPublisher refuses to
    start without it (checked with eclipse-zenoh 1.10.2: "the 'timestamping' setting must be enabled").
    """
    try:
        conf = zenoh.Config.from_file(opts.config_file) if opts.config_file else zenoh.Config()
        if opts.mode is not None:
            conf.insert_json5("mode", json.dumps(opts.mode))
        if opts.connect:
            conf.insert_json5("connect/endpoints", json.dumps(list(opts.connect)))
        if opts.listen:
            conf.insert_json5("listen/endpoints", json.dumps(list(opts.listen)))
        if opts.multicast_scouting is not None:
            conf.insert_json5("scouting/multicast/enabled", json.dumps(bool(opts.multicast_scouting)))
        if need_timestamps:
            conf.insert_json5("timestamping/enabled", "true")
    except zenoh.ZError as exc:
        raise ZenohOutputError(f"invalid Zenoh configuration: {exc}") from exc
    return conf


def open_session(opts: ZenohOptions, *, need_timestamps: bool = True) -> zenoh.Session:
    conf = zenoh_config(opts, need_timestamps=need_timestamps)
    warn_if_exposed(conf)
    try:
        return zenoh.open(conf)
    except zenoh.ZError as exc:
        raise ZenohOutputError(f"cannot open Zenoh session ({_describe(opts)}): {exc}") from exc


def _describe(opts: ZenohOptions) -> str:
    parts = [f"mode={opts.mode or 'peer'}"]
    if opts.listen:
        parts.append("listen=" + ",".join(opts.listen))
    if opts.connect:
        parts.append("connect=" + ",".join(opts.connect))
    if opts.config_file:
        parts.append(f"config={opts.config_file}")
    return " ".join(parts)


# ------------------------------------------------------------------------------------------------
# Exposure: what a session's configuration lets other machines do (a start-up warning, not a refusal).
#: Zenoh's defaults where the config leaves a key null (eclipse-zenoh 1.10 DEFAULT_CONFIG.json5): a session is a
#: peer, multicast scouting is on, and a peer listens on tcp/[::]:0 (every interface) - checked with
#: ``zenoh.Config().get_json("listen/endpoints")`` = {"router": ["tcp/[::]:7447"], "peer": ["tcp/[::]:0"]}.
ZENOH_DEFAULT_MODE = "peer"
ZENOH_DEFAULT_MULTICAST_SCOUTING = True
#: Link protocols that are TLS (quic is TLS 1.3 underneath, zenoh's transport/link/tls settings serve both).
_TLS_PROTOCOLS = frozenset({"tls", "quic"})
#: Link protocols that do not leave the machine (or the point-to-point wire): no network exposure.
_LOCAL_PROTOCOLS = frozenset({"unixsock-stream", "unixpipe", "vsock", "serial"})
_warned: set[str] = set()


def _conf_value(conf: zenoh.Config, key: str) -> Any:
    try:
        return json.loads(conf.get_json(key))
    except (zenoh.ZError, ValueError):
        return None


def _endpoints(conf: zenoh.Config, key: str, mode: str) -> list[str]:
    """An endpoint list of the config, for ``mode`` when the value is per mode ({"router": [...], ...})."""
    v = _conf_value(conf, key)
    if isinstance(v, dict):
        v = v.get(mode, [])
    return [str(e) for e in v] if isinstance(v, list) else []


def _protocol(endpoint: str) -> str:
    return endpoint.split("/", 1)[0].lower() if "/" in endpoint else ""


def _is_loopback(endpoint: str) -> bool:
    """True for an endpoint bound to this machine only (127.0.0.0/8, ::1, localhost, or a local protocol)."""
    if _protocol(endpoint) in _LOCAL_PROTOCOLS:
        return True
    address = endpoint.split("/", 1)[-1].split("?", 1)[0].split("#", 1)[0]
    host = address[1:address.find("]")] if address.startswith("[") else address.rsplit(":", 1)[0]
    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:  # a host name: it may resolve anywhere
        return False


def exposure(conf: zenoh.Config) -> list[str]:
    """What in ``conf`` lets other machines reach the session unprotected (empty: loopback only, or TLS
    with mutual authentication or access control). Reasons are short phrases for one log line."""
    mode = _conf_value(conf, "mode") or ZENOH_DEFAULT_MODE
    listen = [e for e in _endpoints(conf, "listen/endpoints", mode) if not _is_loopback(e)]
    connect = [e for e in _endpoints(conf, "connect/endpoints", mode) if not _is_loopback(e)]
    plain_listen = [e for e in listen if _protocol(e) not in _TLS_PROTOCOLS]
    tls_listen = [e for e in listen if _protocol(e) in _TLS_PROTOCOLS]
    plain_connect = [e for e in connect if _protocol(e) not in _TLS_PROTOCOLS]
    multicast = _conf_value(conf, "scouting/multicast/enabled")
    multicast = ZENOH_DEFAULT_MULTICAST_SCOUTING if multicast is None else bool(multicast)
    # A client with explicit endpoints goes to its router; a peer or router also joins whoever answers.
    scouting = multicast and (mode != "client" or not connect)
    mtls = bool(_conf_value(conf, "transport/link/tls/enable_mtls"))
    acl = bool(_conf_value(conf, "access_control/enabled"))
    reasons = []
    if plain_listen:
        reasons.append(f"listens on {', '.join(plain_listen)} without TLS")
    if tls_listen and not mtls and not acl:
        reasons.append(f"listens on {', '.join(tls_listen)} without client certificates (mTLS)")
    if plain_connect:
        reasons.append(f"connects to {', '.join(plain_connect)} without TLS")
    if scouting:
        reasons.append("multicast scouting is on (it joins any Zenoh node that answers on the LAN)")
    if (plain_listen or scouting or (tls_listen and not mtls)) and not acl:
        reasons.append("no access control: any peer that reaches it may publish on powersvc/**")
    return reasons


def warn_if_exposed(conf: zenoh.Config) -> None:
    """One warning line at start-up when :func:`exposure` finds something (once per process and finding)."""
    reasons = exposure(conf)
    if not reasons:
        return
    line = ("Zenoh session reachable beyond loopback without protection: " + "; ".join(reasons)
            + ". For production use TLS with access control (deploy/README.md, docs/service.md \"Trust\").")
    if line not in _warned:
        _warned.add(line)
        log.warning("%s", line)


# ------------------------------------------------------------------------------------------------
def to_jsonable(obj: Any) -> Any:
    """Dataclasses, mappings, tuples and numpy values -> JSON types; NaN/inf -> None (unknown, not 0)."""
    if obj is None or isinstance(obj, (bool, str)):
        return obj
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        f = float(obj)
        return f if math.isfinite(f) else None
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, Mapping):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple, set, frozenset)):
        return [to_jsonable(v) for v in obj]
    if hasattr(obj, "value") and hasattr(obj, "name"):  # enum
        return to_jsonable(obj.value)
    return str(obj)


def profile_record(profile: Any) -> dict[str, Any]:
    """The profile as the ``powersvc/profile/v1`` record: every field, plus derived battery figures."""
    rec: dict[str, Any] = {"schema": PROFILE_SCHEMA}
    rec["profile"] = to_jsonable(profile)
    derived: dict[str, Any] = {}
    for name in ("n_rotors", "total_mass_kg"):
        if hasattr(profile, name):
            derived[name] = to_jsonable(getattr(profile, name))
    bat = getattr(profile, "battery", None)
    for name in ("nominal_voltage_v", "nominal_energy_wh", "usable_energy_wh", "usable_capacity_ah",
                 "full_voltage_v", "cutoff_voltage_v"):
        if bat is not None and hasattr(bat, name):
            derived[f"battery.{name}"] = to_jsonable(getattr(bat, name))
    rec["derived"] = derived
    return rec


def envelope(schema: str, vehicle: str, record: Mapping[str, Any]) -> dict[str, Any]:
    """A dict record made self-describing: ``schema`` and ``vehicle`` first, NaN -> None."""
    body = to_jsonable(dict(record))
    out = {"schema": schema, "vehicle": str(vehicle)}
    body.pop("schema", None)
    body.pop("vehicle", None)
    out.update(body)
    if "t_s" not in out:
        out["t_s"] = None
    return out


def dumps(record: Mapping[str, Any]) -> str:
    # allow_nan=False: a NaN that slipped through to_jsonable is a bug, not a JSON extension to emit.
    return json.dumps(record, separators=(",", ":"), allow_nan=False)


# ------------------------------------------------------------------------------------------------
class VehiclePublisher:
    """Everything one vehicle puts on Zenoh. Thread-safe: queryable callbacks run on Zenoh threads."""

    def __init__(self, session: zenoh.Session, vehicle: str, *, profile: Any = None,
                 cache_samples: int = CACHE_SAMPLES) -> None:
        self.session = session
        self.vehicle = vehicle_chunk(vehicle)
        self._lock = threading.Lock()
        self._latest_state: str | None = None
        self._profile_json = dumps(profile_record(profile)) if profile is not None else None
        self._closed = False
        self.n_published = {t: 0 for t in TOPICS}
        schemas = {"prediction": PREDICTION_SCHEMA, "power": POWER_SCHEMA, "state": STATE_SCHEMA,
                   "pack_state": PACK_STATE_SCHEMA}
        self._pubs: dict[str, Any] = {}
        self._queryables: list[Any] = []
        self._token = None
        try:
            for topic in TOPICS:
                self._pubs[topic] = zenoh.ext.declare_advanced_publisher(
                    session, key(self.vehicle, topic), encoding=json_encoding(schemas[topic]),
                    cache=zenoh.ext.CacheConfig(cache_samples),
                    # Publisher detection: a liveliness token per publisher, so ground tools can list
                    # publishers (AdvancedSubscriber.detect_publishers).
                    publisher_detection=True)
            self._queryables.append(session.declare_queryable(key(self.vehicle, "state"), self._on_state_query))
            self._queryables.append(session.declare_queryable(key(self.vehicle, "profile"), self._on_profile_query))
            self._token = session.liveliness().declare_token(key(self.vehicle, "alive"))
        except zenoh.ZError as exc:
            self.close()
            raise ZenohOutputError(f"cannot declare Zenoh entities for vehicle {vehicle}: {exc}") from exc
        log.info("zenoh: publishing powersvc/%s/{prediction,power,state,pack_state}, queryables state/profile, "
                 "token alive",
                 self.vehicle)

    # --- publish ----------------------------------------------------------------------------------
    def publish(self, prediction: Prediction) -> dict[str, Any]:
        rec = prediction.to_json()
        self._put("prediction", rec)
        return rec

    def publish_gone(self, t_s: float, reason: str) -> dict[str, Any]:
        """The vehicle's last record: it was evicted (telemetry silent for ``--evict-after-s``). Flags
        ``gone`` and ``stale``, every figure null, ``reasons.gone`` says why; ``t_s`` is the vehicle's
        last. The caller closes the publisher next (its liveliness token goes with it)."""
        p = Prediction(t_s=t_s, vehicle=self.vehicle, converged=False, soc=math.nan, soc_sigma=math.nan,
                       energy_remaining_wh=math.nan, power_measured_w=math.nan, power_model_w=math.nan,
                       rotor_power_w=(), time_remaining_s={}, reasons={"gone": reason}, stale=True,
                       flags=("stale", "gone"))
        return self.publish(p)

    def publish_power(self, power: Mapping[str, Any]) -> dict[str, Any]:
        rec = envelope(POWER_SCHEMA, self.vehicle, power)
        self._put("power", rec)
        return rec

    def publish_state(self, state: Mapping[str, Any]) -> dict[str, Any]:
        rec = envelope(STATE_SCHEMA, self.vehicle, state)
        text = dumps(rec)
        with self._lock:
            self._latest_state = text
        self._put_text("state", text)
        return rec

    def publish_pack_state(self, record: Mapping[str, Any]) -> None:
        """The learned pack state (``PackState.to_json()``), for a standby instance."""
        self._put("pack_state", record)

    def _put(self, topic: str, rec: Mapping[str, Any]) -> None:
        self._put_text(topic, dumps(rec))

    def _put_text(self, topic: str, text: str) -> None:
        if self._closed:
            return
        try:
            self._pubs[topic].put(text)
            self.n_published[topic] += 1
        except zenoh.ZError as exc:  # a closed session or congestion: log, the next tick retries
            log.warning("zenoh put on %s failed: %s", key(self.vehicle, topic), exc)

    # --- queryables --------------------------------------------------------------------------------
    def _on_state_query(self, query: zenoh.Query) -> None:
        with self._lock:
            text = self._latest_state
        if text is None:
            query.reply_err(json.dumps({"error": "no state yet", "vehicle": self.vehicle}),
                            encoding=zenoh.Encoding.APPLICATION_JSON)
            return
        query.reply(key(self.vehicle, "state"), text, encoding=json_encoding(STATE_SCHEMA))

    def _on_profile_query(self, query: zenoh.Query) -> None:
        if self._profile_json is None:
            query.reply_err(json.dumps({"error": "no profile", "vehicle": self.vehicle}),
                            encoding=zenoh.Encoding.APPLICATION_JSON)
            return
        query.reply(key(self.vehicle, "profile"), self._profile_json, encoding=json_encoding(PROFILE_SCHEMA))

    # --- lifecycle -----------------------------------------------------------------------------------
    def close(self) -> None:
        """Undeclare the liveliness token first (so watchers see the service go), then the rest."""
        if self._closed:
            return
        self._closed = True
        entities = ([self._token] if self._token is not None else []) + self._queryables + list(self._pubs.values())
        for ent in entities:
            try:
                ent.undeclare()
            except zenoh.ZError as exc:  # session already closed: nothing left to undeclare
                log.debug("undeclare failed: %s", exc)
        self._token = None


class ZenohOutput:
    """A Zenoh session plus one :class:`VehiclePublisher` per vehicle (created on first use)."""

    def __init__(self, opts: ZenohOptions | None = None, *, session: zenoh.Session | None = None,
                 profile_for: Callable[[str], Any] | None = None) -> None:
        self._own_session = session is None
        self.session = session if session is not None else open_session(opts or ZenohOptions())
        self._profile_for = profile_for
        self.vehicles: dict[str, VehiclePublisher] = {}
        self._closed = False

    def for_vehicle(self, vehicle: str, *, profile: Profile | None = None) -> VehiclePublisher:
        pub = self.vehicles.get(vehicle)
        if pub is None:
            if profile is None and self._profile_for is not None:
                profile = self._profile_for(vehicle)
            pub = self.vehicles[vehicle] = VehiclePublisher(self.session, vehicle, profile=profile)
        return pub

    def drop_vehicle(self, vehicle: str) -> None:
        """Close the vehicle's publisher (liveliness token first) and forget it; ``for_vehicle`` makes
        a new one if the vehicle comes back."""
        pub = self.vehicles.pop(vehicle, None)
        if pub is not None:
            pub.close()

    def pack_state_feed(self) -> "PackStateFeed":
        """A subscriber to every vehicle's ``pack_state`` on this session (see :class:`PackStateFeed`)."""
        return PackStateFeed(self.session)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for pub in self.vehicles.values():
            pub.close()
        if self._own_session:
            try:
                self.session.close()
            except zenoh.ZError as exc:
                log.debug("session close failed: %s", exc)

    def __enter__(self) -> "ZenohOutput":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# ------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Received:
    """One decoded sample as a subscriber sees it."""

    key: str
    encoding: str
    schema: str | None
    record: Any
    kind: str = "put"


def schema_of_encoding(encoding: str) -> str | None:
    """``application/json;powersvc/prediction/v1`` -> ``powersvc/prediction/v1``."""
    _, sep, schema = str(encoding).partition(";")
    return schema or None if sep else None


def decode_sample(sample: zenoh.Sample) -> Received:
    enc = str(sample.encoding)
    kind = "delete" if sample.kind == zenoh.SampleKind.DELETE else "put"
    record: Any = None
    if kind == "put":
        text = sample.payload.to_bytes().decode("utf-8", errors="replace")
        try:
            record = json.loads(text)
        except json.JSONDecodeError:
            record = text
    return Received(key=str(sample.key_expr), encoding=enc, schema=schema_of_encoding(enc), record=record, kind=kind)


def subscribe(session: zenoh.Session, key_expr: str, callback: Callable[[Received], None], *,
              history: bool = True):
    """An AdvancedSubscriber on ``key_expr`` that also receives the publishers' cached last samples
    (late joiner), calling ``callback(Received)`` on a Zenoh thread. Returns the subscriber (undeclare it)."""

    def on_sample(sample: zenoh.Sample) -> None:
        try:
            callback(decode_sample(sample))
        except Exception:  # noqa: BLE001 - a user callback must not kill Zenoh's thread; logged with traceback
            log.exception("subscriber callback failed on %s", sample.key_expr)

    # detect_late_publishers stays off: with eclipse-zenoh 1.10.2 and a wildcard key through a router
    # it made the initial history query racy (the cached sample arrived in about half the runs; off:
    # every run). A publisher that appears after the subscriber is received live anyway.
    hist = zenoh.ext.HistoryConfig(detect_late_publishers=False, max_samples=CACHE_SAMPLES) if history else None
    return zenoh.ext.declare_advanced_subscriber(session, key_expr, on_sample, history=hist)


class PackStateFeed:
    """The latest ``powersvc/<v>/pack_state`` record of every vehicle another instance publishes: a
    standby's restore candidates. Records are kept as received (JSON objects); the service checks them
    (``PackState.from_json``, then the engine's fit check). Only records whose ``vehicle`` matches the
    key's are kept, for at most ``MAX_VEHICLES_LIMIT`` vehicles (MAVLink has 255 system ids). A
    standby must be subscribed before the primary dies: the primary's cache goes
    with it (a Zenoh storage on ``powersvc/*/pack_state`` keeps the last one beyond that)."""

    def __init__(self, session: zenoh.Session) -> None:
        self._lock = threading.Lock()
        self._latest: dict[str, dict[str, Any]] = {}
        self.n_received = 0
        self.n_ignored = 0
        self._sub = subscribe(session, f"{KEY_ROOT}/*/pack_state", self._on_record)

    def _on_record(self, r: Received) -> None:
        vehicle = r.key.split("/")[1]
        rec = r.record
        if r.kind != "put" or not isinstance(rec, dict) or rec.get("vehicle") != vehicle:
            self.n_ignored += 1
            return
        with self._lock:
            if vehicle not in self._latest and len(self._latest) >= MAX_VEHICLES_LIMIT:
                self.n_ignored += 1  # bounded: a peer publishing under made-up vehicle ids gains nothing
                return
            self._latest[vehicle] = rec
            self.n_received += 1

    def latest(self, vehicle: str) -> dict[str, Any] | None:
        with self._lock:
            rec = self._latest.get(str(vehicle))
        return None if rec is None else dict(rec)

    def close(self) -> None:
        try:
            self._sub.undeclare()
        except zenoh.ZError as exc:  # session already closed
            log.debug("pack_state subscriber undeclare failed: %s", exc)


def watch_liveliness(session: zenoh.Session, key_expr: str, callback: Callable[[str, bool], None]):
    """Liveliness subscriber with history: ``callback(key, alive)`` for present and future tokens."""

    def on_sample(sample: zenoh.Sample) -> None:
        callback(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)

    return session.liveliness().declare_subscriber(key_expr, on_sample, history=True)


def query(session: zenoh.Session, selector: str, *, timeout_s: float = 2.0) -> list[Received]:
    """``session.get`` and decode the successful replies (errors are logged and skipped)."""
    out: list[Received] = []
    for reply in session.get(selector, timeout=timeout_s):
        if reply.ok is not None:
            out.append(decode_sample(reply.ok))
        else:
            log.info("query %s: error reply %s", selector, reply.err.payload.to_string())
    return out


def alive_vehicles(session: zenoh.Session, *, timeout_s: float = 2.0) -> list[str]:
    """Vehicle ids with a live ``powersvc/<v>/alive`` token right now."""
    out = []
    for reply in session.liveliness().get(f"{KEY_ROOT}/*/alive", timeout=timeout_s):
        if reply.ok is not None:
            out.append(str(reply.ok.key_expr).split("/")[1])
    return sorted(out)


def iter_keys(vehicle: str) -> Iterable[str]:
    return [key(vehicle, t) for t in (*TOPICS, "profile", "alive")]

