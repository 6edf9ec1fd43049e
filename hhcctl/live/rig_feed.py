"""The rig's side of the live view: each revolution and the rig state, as messages.

:class:`RigFeed` is the rig's ``on_revolution`` observer (:class:`hhcctl.hil.rig.Rig`).
In the serving thread it only takes a copy of the revolution and of the rig state and
queues them (at most :data:`MAX_RATE_HZ` a second of wall time; the rest are counted as
``decimated``, so a rig run 1000x faster than real time is shown, not drowned); the
encoding happens in the publisher's thread.
"""

from __future__ import annotations

import time

import numpy as np

from hhcctl.formats.recording import ArraySource, DamageReport, Recording
from hhcctl.formats.tedas import parse_channels
from hhcctl.hil.rig import dynamic_vector
from hhcctl.live.timeline import balance_topics, encoder_for
from hhcctl.live.topics import RIG_STATE, TOPIC_RIG_HARMONICS, TOPIC_RIG_REVOLUTION, Message, json_message

__all__ = ["RigFeed", "MAX_RATE_HZ", "layout_recording"]

#: Revolutions (and rig states) published per second of wall time at most.
MAX_RATE_HZ = 30.0


def layout_recording(header: dict) -> Recording:
    """A recording with no revolutions that carries ``header``'s layout (for the encoder)."""
    channels = parse_channels(header)
    S = int(header["samples_per_rev"])
    empty = np.zeros(0)
    return Recording(path="<rig>", header=header, samples_per_rev=S, channels=channels,
                     rev_index=empty.astype(np.uint32), t_pulse_ns=empty.astype(np.uint64),
                     period_ns=empty.astype(np.uint32), status=empty.astype(np.uint16),
                     overrange=np.zeros((0, len(channels)), bool), damage=DamageReport(),
                     source=ArraySource(np.zeros((0, S, len(channels)), np.int16)))


def _labels(n_blades: int) -> list[str]:
    return [f"offset_{b + 1:02d}" for b in range(n_blades)] + [
        f"{n}{cs}" for n in (2, 3, 4, 5) for cs in ("c", "s")]


class RigFeed:
    """Publish a rig's revolutions and state.

    Parameters
    ----------
    publisher : hhcctl.live.publisher.Publisher
    rig : hhcctl.hil.rig.Rig
    max_rate_hz : float
        Revolutions published per second of wall time at most.

    Notes
    -----
    The channel layout comes from the plant's header, read once at the first published
    revolution, in the serving thread, while the plant is idle (the plant may live in
    another process, whose link only the serving thread may use).
    """

    def __init__(self, publisher, rig, max_rate_hz: float = MAX_RATE_HZ):
        self.publisher = publisher
        self.encoder = None
        self.labels = _labels(rig.n_blades)
        self._min_dt = int(1e9 / max_rate_hz)
        self._last = 0
        self.decimated = 0
        self._move = (None, 0.0)  # (target vector, distance when it was set)

    def attach(self, rig) -> None:
        """Observe ``rig`` (its ``on_revolution``)."""
        rig.on_revolution = self.on_revolution

    def on_revolution(self, rig, revs) -> None:
        """The rig's observer: copy, queue, return (serving thread)."""
        now = time.time_ns()
        if now - self._last < self._min_dt:
            self.decimated += 1
            return
        self._last = now
        if self.encoder is None:
            self.encoder = encoder_for(layout_recording(rig.plant.header()))
            self.rev_topic, self.harm_topic = balance_topics(
                self.encoder, TOPIC_RIG_REVOLUTION, TOPIC_RIG_HARMONICS)
        counts = np.array(np.asarray(revs.counts)[-1:], dtype=np.int16)
        heads = [np.array(np.asarray(getattr(revs, k)).reshape(-1)[-1:]) for k in
                 ("rev_index", "t_pulse_ns", "period_ns", "status")]
        state = rig.state()
        self.publisher.submit("rig", lambda: self._messages(now, counts, heads, state))

    def _messages(self, now: int, counts, heads, state: dict) -> list[Message]:
        revs, harms = self.encoder.encode(counts, *heads)
        applied = dynamic_vector(state["controls"])
        target = dynamic_vector(state["target"])
        remaining = float(np.max(np.abs(target - applied))) if applied.size else 0.0
        prev, d0 = self._move
        if prev is None or not np.array_equal(prev, target):
            self._move = (target, remaining)
            d0 = remaining
        progress = 1.0 if d0 <= 0 else max(0.0, min(1.0, 1.0 - remaining / d0))
        live = self.publisher.stats()
        live["decimated"] = self.decimated
        doc = {
            "rev_index": state.get("rev_index"), "revolutions": state.get("revolutions"),
            "plant_time_s": state.get("plant_time_s"), "labels": self.labels[:applied.size],
            "applied_deg": applied.tolist(), "target_deg": target.tolist(),
            "controls": state.get("controls"), "target": state.get("target"),
            "limits": {k: (state.get("limits") or {}).get(k) for k in (
                "tracking_max_offset_deg", "hhc_max_deg", "hhc_constraint", "max_step_deg",
                "slew_deg_per_s")},
            "slew": {"ramping": bool(state.get("ramping")), "remaining_deg": remaining,
                     "progress": progress},
            "watchdog": state.get("watchdog"), "counters": state.get("counters"),
            "recording": state.get("recording"), "settled": bool(state.get("settled")),
            "plant_fault": state.get("plant_fault", ""), "live": live,
        }
        return [Message(self.rev_topic, now, revs[0]), Message(self.harm_topic, now, harms[0]),
                json_message(RIG_STATE, now, doc)]
