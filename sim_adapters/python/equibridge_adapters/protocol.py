"""Compatibility module: the names that lived here before the package was split, re-exported
from the modules that now hold them (keys, wire, codec, rejects, params, session, simulator,
episode, adapter; mirroring the Rust `bridge` and `sim` crates). New code imports from those."""

from .adapter import Adapter, AdapterConfig, AdapterStats, base_parser, run_adapter
from .codec import (
    DEFAULT_MAX_MESSAGE,
    MAX_NESTING,
    _decode_versioned,
    decode_action,
    decode_control_request,
    decode_frame_bundle,
    encode,
    error_reply,
)
from .episode import LATE_IN_A_ROW_WARNING, TIME_EPS, EpisodeCore, StepOutcome, sanitize_expert
from .keys import DEFAULT_PREFIX, NODE_ID_RE, PARAM_NAME_RE
from .params import ParamError, ParamStore, serve_params
from .rejects import Rejects
from .session import (
    CLIENT_CONNECT_TIMEOUT_MS,
    CONFIG_PATH_KEYS,
    RENDEZVOUS_PORT,
    add_zenoh_args,
    open_session,
    zenoh_config,
)
from .simulator import RigConfig, SimError, Simulator
from .wire import (
    DRIVERS,
    F32_MAX,
    MAX_CAMERA_NAMES,
    MAX_EPISODE_STEPS,
    REJECT_KINDS,
    SCHEMA_VERSION,
    ResetRequest,
    WireError,
    camera_info,
)

__all__ = [
    "CLIENT_CONNECT_TIMEOUT_MS", "CONFIG_PATH_KEYS", "DEFAULT_MAX_MESSAGE", "DEFAULT_PREFIX", "DRIVERS", "F32_MAX",
    "LATE_IN_A_ROW_WARNING", "MAX_CAMERA_NAMES", "MAX_EPISODE_STEPS", "MAX_NESTING", "NODE_ID_RE", "PARAM_NAME_RE",
    "REJECT_KINDS", "RENDEZVOUS_PORT", "SCHEMA_VERSION", "TIME_EPS", "Adapter", "AdapterConfig", "AdapterStats",
    "EpisodeCore", "ParamError", "ParamStore", "Rejects", "ResetRequest", "RigConfig", "SimError", "Simulator",
    "StepOutcome", "WireError", "_decode_versioned", "add_zenoh_args", "base_parser", "camera_info", "decode_action",
    "decode_control_request", "decode_frame_bundle", "encode", "error_reply", "open_session", "run_adapter",
    "sanitize_expert", "serve_params", "zenoh_config",
]
