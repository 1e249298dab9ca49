"""Live Foxglove: the live view's ticks on a Foxglove WebSocket server bound to 127.0.0.1.

Runs in the live view's sender process (``live_sender.py``), never in the loop's.
The server is the Foxglove SDK's (``foxglove.start_server``, foxglove-sdk 0.30),
on its own ``foxglove.Context`` so nothing else in the process publishes to it.
The topics are those of the log, in the same ros2msg/CDR encodings and with the
same encoders (``logs/schema.py``), so ``docs/foxglove-layout.json`` works on the
live stream as on a log file:

* ``/ffotsmc/tick``: ``ffotsmc_msgs/msg/LiveTick``, the fields of ControlTick that
  the view carries (k, t, x, x_d, e, s, psi_hat, tau, ee, ee_d, period_s,
  compute_s, feedback_age_s), at the view's rate;
* arm runs with a URDF: ``/robot_description``, ``/tf_static`` (re-sent every
  :data:`LATCH_S`, since a WebSocket client that connects late would otherwise
  never see them), ``/tf`` and ``/end_effector/actual`` / ``desired``.

Message times are the wall clock at the first batch plus control time.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from ffotsmc_cli.logs.schema import (
    CDR_LE_HEADER,
    EE_ACTUAL_TOPIC,
    EE_DESIRED_TOPIC,
    EE_SIGNALS,
    POINT_STAMPED_MSGDEF,
    POINT_STAMPED_SCHEMA,
    ROBOT_DESCRIPTION_TOPIC,
    STRING_MSGDEF,
    STRING_SCHEMA,
    TF_MSGDEF,
    TF_SCHEMA,
    TF_STATIC_TOPIC,
    TF_TOPIC,
    TICK_TOPIC,
    TIMING_SIGNALS,
    JOINT_SIGNALS,
    PointStampedEncoder,
    TFMessageEncoder,
    encode_string,
    schema_dtype,
)

LIVE_TICK_SCHEMA = "ffotsmc_msgs/msg/LiveTick"
#: Fields of ControlTick the live tick carries, per joint.
LIVE_JOINT_FIELDS = ("x", "x_d", "e", "s", "psi_hat", "tau")
#: How often the latched topics (/robot_description, /tf_static) are sent again (s).
LATCH_S = 2.0


def live_tick_schema(n_joints: int, with_ee: bool) -> str:
    """ros2msg text of LiveTick: ControlTick's fields that the live view carries."""
    lines = [
        "# A control tick of ffotsmc as the live view sends it (a subset of ffotsmc_msgs/msg/ControlTick).",
        "uint64 k  # sample index since the start of the run",
        "float64 t  # control time since the start of the run (s)",
    ]
    lines += [f"float64[{n_joints}] {f}  # {JOINT_SIGNALS[f]}" for f in LIVE_JOINT_FIELDS]
    if with_ee:
        lines += [f"float64[3] {f}  # {doc}" for f, doc in EE_SIGNALS.items()]
    lines += [f"float64 {f}  # {doc}" for f, doc in TIMING_SIGNALS.items()]
    return "\n".join(lines) + "\n"


class FoxgloveOutput:
    """The live view's Foxglove output (module docstring)."""

    def __init__(self, cfg: dict[str, Any], ref_ee: np.ndarray | None) -> None:
        import foxglove

        from ffotsmc_cli.viewer.foxglove_topics import description_text, kinematics_from_metadata

        self._fg = foxglove
        self.ctx = ctx = foxglove.Context()
        self.server = foxglove.start_server(
            name=f"ffotsmc {cfg['name']} {cfg['variant']}",
            host="127.0.0.1",
            port=int(cfg["foxglove_port"]),
            context=ctx,
        )
        n, self.has_ee = int(cfg["n_joints"]), bool(cfg["has_ee"])
        text = live_tick_schema(n, self.has_ee)
        self.dtype = schema_dtype(text)
        self.tick = self._channel(TICK_TOPIC, LIVE_TICK_SCHEMA, text)
        self.kin = kinematics_from_metadata(cfg.get("metadata", {}), list(cfg["joint_names"]))
        self.t0_ns: int | None = None
        self._latched: list[tuple[Any, bytes]] = []
        self._latched_at = -np.inf
        if self.kin is not None:
            static = self.kin.static_transforms()
            enc = TFMessageEncoder([(p, c) for p, c, _t, _r in static])
            self._static = (enc, [t for *_x, t, _r in static], [r for *_x, r in static])
            self._desc = encode_string(description_text(self.kin.model))
            self.desc_ch = self._channel(ROBOT_DESCRIPTION_TOPIC, STRING_SCHEMA, STRING_MSGDEF)
            self.static_ch = self._channel(TF_STATIC_TOPIC, TF_SCHEMA, TF_MSGDEF)
            self.tf_ch = self._channel(TF_TOPIC, TF_SCHEMA, TF_MSGDEF)
            self.ee_ch = self._channel(EE_ACTUAL_TOPIC, POINT_STAMPED_SCHEMA, POINT_STAMPED_MSGDEF)
            self.eed_ch = self._channel(EE_DESIRED_TOPIC, POINT_STAMPED_SCHEMA, POINT_STAMPED_MSGDEF)
            self._tf = TFMessageEncoder([(j.parent, j.child) for j in self.kin.driven])
            self._pt = PointStampedEncoder(self.kin.model.root)

    def _channel(self, topic: str, schema_name: str, text: str) -> Any:
        fg = self._fg
        schema = fg.Schema(name=schema_name, encoding="ros2msg", data=text.encode())
        return fg.Channel(topic, schema=schema, message_encoding="cdr", context=self.ctx)

    def send(self, t: np.ndarray, k: np.ndarray, cols: dict[str, np.ndarray]) -> None:
        if self.t0_ns is None:
            self.t0_ns = time.time_ns() - round(float(t[0]) * 1e9)
        stamps = [self.t0_ns + round(float(v) * 1e9) for v in t]
        rec = np.zeros(len(t), dtype=self.dtype)
        rec["k"], rec["t"] = k, t
        for name in rec.dtype.names or ():
            if name not in ("k", "t"):
                rec[name] = cols[name]
        log = self.tick.log
        for i, ts in enumerate(stamps):
            log(CDR_LE_HEADER + rec[i].tobytes(), log_time=ts)
        if self.kin is None:
            return
        now = time.monotonic()
        if now - self._latched_at >= LATCH_S:  # for clients that connected since
            self._latched_at = now
            enc, trans, rot = self._static
            self.desc_ch.log(self._desc, log_time=stamps[0])
            self.static_ch.log(enc.encode(stamps[0], trans, rot), log_time=stamps[0])
        x, ee, ee_d = cols["x"], cols["ee"], cols["ee_d"]
        kin, pt = self.kin, self._pt
        for i, ts in enumerate(stamps):
            if not np.isfinite(x[i]).all():
                continue
            trans, rot = kin.joint_transforms(x[i])
            self.tf_ch.log(self._tf.encode(ts, trans, rot), log_time=ts)
            a = ee[i] if np.isfinite(ee[i]).all() else kin.end_effector(x[i])
            d = ee_d[i] if np.isfinite(ee_d[i]).all() else kin.end_effector(cols["x_d"][i])
            self.ee_ch.log(pt.encode(ts, a), log_time=ts)
            self.eed_ch.log(pt.encode(ts, d), log_time=ts)

    def close(self, timeout_s: float) -> None:
        self.server.stop()


__all__ = ["LIVE_TICK_SCHEMA", "FoxgloveOutput", "live_tick_schema"]
