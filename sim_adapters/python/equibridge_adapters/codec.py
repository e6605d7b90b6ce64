"""Encoding and the validating decoders (as Rust's `bridge::codec`), checking in the Rust order:
size cap, CBOR well-formedness, version, ids, finiteness, shapes; each failure a `WireError` of
its own kind, so that nodes count rejects per kind."""

from __future__ import annotations

import io
import math
from typing import Any

import cbor2

from .wire import DRIVERS, F32_MAX, MAX_CAMERA_NAMES, MAX_EPISODE_STEPS, SCHEMA_VERSION, ResetRequest, WireError

DEFAULT_MAX_MESSAGE = 32 * 1024 * 1024


def encode(msg: Any) -> bytes:
    """One CBOR item; bytes become byte strings (major type 2), never arrays of integers."""
    return cbor2.dumps(msg)


def _is_uint(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and 0 <= v < 2**64


def _is_num(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


MAX_NESTING = 128  # arrays and maps, the message's own map included (as the Rust decoder)


def _nesting_ok(msg: Any) -> bool:
    """Whether `msg` nests at most MAX_NESTING containers deep (iterative: no recursion limit)."""
    stack = [(msg, 1)]
    while stack:
        v, d = stack.pop()
        if isinstance(v, (list, dict)):
            if d > MAX_NESTING:
                return False
            stack.extend((x, d + 1) for x in (v.values() if isinstance(v, dict) else v))
    return True


def _decode_versioned(payload: bytes, max_message: int = DEFAULT_MAX_MESSAGE) -> dict:
    """Size cap, CBOR well-formedness, then the version (checked before any field so that a newer
    schema is reported as such rather than as whatever field mismatch it causes)."""
    if len(payload) > max_message:
        raise WireError("oversized", f"message of {len(payload)} bytes is over the {max_message}-byte cap")
    try:
        stream = io.BytesIO(payload)
        msg = cbor2.CBORDecoder(stream).decode()
    except Exception as e:  # cbor2 raises several exception types for garbage; all mean malformed
        raise WireError("malformed", f"not CBOR: {e}") from None
    if stream.tell() != len(payload):
        raise WireError("malformed", f"{len(payload) - stream.tell()} bytes after the message")
    if not _nesting_ok(msg):
        raise WireError("malformed", f"nested deeper than {MAX_NESTING} arrays and maps")
    if not isinstance(msg, dict):
        raise WireError("malformed", f"expected a map, got {type(msg).__name__}")
    version = msg.get("version")
    if not (isinstance(version, int) and not isinstance(version, bool) and 0 <= version < 65536):
        raise WireError("malformed", f"missing or mistyped field version: {version!r}")
    if version != SCHEMA_VERSION:
        raise WireError("unknown_version", f"unknown schema version {version} (this node speaks {SCHEMA_VERSION})")
    return msg


def _finite_f32(v: float) -> bool:
    return math.isfinite(v) and abs(v) <= F32_MAX


def decode_action(payload: bytes, expected_sim: str | None, n_actions: int | None,
                  max_message: int = DEFAULT_MAX_MESSAGE) -> dict:
    """Validates an `Action`; an empty `values` list is accepted as an acknowledgement."""
    msg = _decode_versioned(payload, max_message)
    sim_id = msg.get("sim_id")
    if not isinstance(sim_id, str):
        raise WireError("malformed", f"missing or mistyped field sim_id: {sim_id!r}")
    for f in ("episode", "step"):
        if not _is_uint(msg.get(f)):
            raise WireError("malformed", f"missing or mistyped field {f}: {msg.get(f)!r}")
    values = msg.get("values")
    if not isinstance(values, list) or not all(_is_num(v) for v in values):
        raise WireError("malformed", f"missing or mistyped field values: {values!r}")
    if expected_sim is not None and sim_id != expected_sim:
        raise WireError("id_mismatch", f"message names {sim_id!r} but arrived on the key of {expected_sim!r}")
    values = [float(v) for v in values]
    if not all(_finite_f32(v) for v in values):
        raise WireError("non_finite", "non-finite number in values")
    if n_actions is not None and values and len(values) != n_actions:
        raise WireError("bad_shape", f"{len(values)} action values, expected {n_actions}")
    return {"version": SCHEMA_VERSION, "sim_id": sim_id, "episode": msg["episode"], "step": msg["step"],
            "values": values}


def decode_frame_bundle(payload: bytes, expected_sim: str | None, cameras: int | None,
                        max_message: int = DEFAULT_MAX_MESSAGE) -> dict:
    """Validates a `FrameBundle` as a learner must (image count and byte lengths, finiteness)."""
    b = _decode_versioned(payload, max_message)
    try:
        sim_id, image, images, state = b["sim_id"], b["image"], b["images"], b["state"]
        for f in ("episode", "step"):
            if not _is_uint(b[f]):
                raise WireError("malformed", f"mistyped field {f}")
        if not isinstance(sim_id, str) or not isinstance(images, list) or not isinstance(state, dict):
            raise WireError("malformed", "mistyped sim_id, images or state")
        if b["driver"] not in DRIVERS or not isinstance(b["done"], bool):
            raise WireError("malformed", f"bad driver {b['driver']!r} or done")
        w, h, enc = int(image["width"]), int(image["height"]), image["encoding"]
        nums = list(b["expert_action"]) + list(b["applied_action"]) + list(state["position"]) + [
            state["yaw"], state["speed"], state["cross_track_error"], state.get("vertical_error", 0.0),
            state["progress"], b["sim_time"]]
        if not all(_is_num(x) for x in nums) or not all(isinstance(i, bytes) for i in images):
            raise WireError("malformed", "mistyped numbers or images")
    except (KeyError, TypeError, ValueError) as e:
        raise WireError("malformed", f"missing or mistyped field: {e}") from None
    if expected_sim is not None and sim_id != expected_sim:
        raise WireError("id_mismatch", f"bundle names {sim_id!r} but arrived on the key of {expected_sim!r}")
    if not all(math.isfinite(float(x)) for x in nums):
        raise WireError("non_finite", "non-finite number in bundle")
    if not (0 < w <= 8192 and 0 < h <= 8192):
        raise WireError("bad_shape", f"image size {w}x{h} outside 1..=8192")
    if cameras is not None and len(images) != cameras:
        raise WireError("bad_shape", f"{len(images)} images for a rig of {cameras} cameras")
    if not images:
        raise WireError("bad_shape", "no images")
    if all(len(img) == 0 for img in images):
        raise WireError("bad_shape", "every image is empty")
    if enc == "rgb8":
        for i, img in enumerate(images):
            # Empty: a camera the episode did not ask to render (reset.cameras).
            if img and len(img) != w * h * 3:
                raise WireError("bad_shape", f"image {i} has {len(img)} bytes, {w}x{h} RGB8 needs {w * h * 3}")
    return b


def decode_control_request(payload: bytes) -> ResetRequest | str:
    """Returns a `ResetRequest` or the string "stop"; raises `WireError` naming the bad field."""
    msg = _decode_versioned(payload)
    cmd = msg.get("command")
    if cmd == "stop":
        return "stop"
    if not (isinstance(cmd, dict) and len(cmd) == 1 and isinstance(cmd.get("reset"), dict)):
        raise WireError("malformed", f"command must be \"stop\" or {{\"reset\": {{...}}}}, got {cmd!r}")
    r = cmd["reset"]
    seed = r.get("seed")
    if not _is_uint(seed):
        raise WireError("malformed", f"reset.seed must be an unsigned integer, got {seed!r}")
    theme = r.get("theme")
    if theme is not None and not isinstance(theme, str):
        raise WireError("malformed", f"reset.theme must be text, got {theme!r}")
    driver = r.get("driver")
    if driver is not None and driver not in ("expert", "policy"):
        ok = (isinstance(driver, dict) and len(driver) == 1 and isinstance(driver.get("mixed"), dict)
              and _is_num(driver["mixed"].get("beta")))
        if not ok:
            raise WireError("malformed", f"reset.driver must be \"expert\", \"policy\" or "
                                         f"{{\"mixed\": {{\"beta\": float}}}}, got {driver!r}")
        if not math.isfinite(float(driver["mixed"]["beta"])):
            raise WireError("non_finite", "non-finite number in reset.driver.mixed.beta")
    speed = r.get("speed")
    if speed is not None:
        if not _is_num(speed):
            raise WireError("malformed", f"reset.speed must be a number, got {speed!r}")
        if not math.isfinite(float(speed)):
            raise WireError("non_finite", "non-finite number in reset.speed")
    max_steps = r.get("max_steps")
    if max_steps is not None and not (_is_uint(max_steps) and max_steps < 2**32):
        raise WireError("malformed", f"reset.max_steps must be an unsigned integer, got {max_steps!r}")
    if max_steps is not None and max_steps > MAX_EPISODE_STEPS:
        raise WireError("bad_shape", f"reset.max_steps {max_steps} over the cap of {MAX_EPISODE_STEPS}")
    noise_seed = r.get("noise_seed")
    if noise_seed is not None and not _is_uint(noise_seed):
        raise WireError("malformed", f"reset.noise_seed must be an unsigned integer, got {noise_seed!r}")
    cameras = r.get("cameras")
    if cameras is not None and not (isinstance(cameras, list) and all(isinstance(c, str) for c in cameras)):
        raise WireError("malformed", f"reset.cameras must be a list of camera names, got {cameras!r}")
    if cameras is not None and len(cameras) > MAX_CAMERA_NAMES:
        raise WireError("malformed", f"reset.cameras: more than {MAX_CAMERA_NAMES} names")
    return ResetRequest(seed=seed, theme=theme, driver=driver,
                        speed=None if speed is None else float(speed), max_steps=max_steps,
                        noise_seed=noise_seed, cameras=cameras)


def error_reply(code: str, message: str) -> bytes:
    return encode({"version": SCHEMA_VERSION, "code": code, "message": message})
