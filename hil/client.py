"""The rig client: requests with retries, proposal checks, push, record, status, watch.

Every request is retried with a fresh sequence number until an authenticated answer
arrives or a total timeout passes; set-controls carries a command id so that a retry
after a lost ack is applied once by the rig. :func:`push` re-checks a proposal file
(integrity, its own limits, the rig's limits, the T file's hash), asks the operator and
writes every step to a journal of fsynced JSON lines.
"""

from __future__ import annotations

import base64
import hashlib
import json
import math
import os
import secrets
import socket
import time
from collections import deque
from dataclasses import dataclass, field

from hhcctl.atomic_files import file_sha256
from hhcctl.errors import FormatError, InputError, RefusedError
from hhcctl.hil import protocol as P
from hhcctl.hil.rig import HHC_HARMONICS, LIMIT_TOL_DEG, hhc_form
from hhcctl.pipelines.proposal import canonical_sha256

__all__ = [
    "RigRefused",
    "RigTimeout",
    "RigClient",
    "RigStatus",
    "PushResult",
    "RecordResult",
    "Proposal",
    "Journal",
    "parse_address",
    "load_proposal",
    "check_proposal_against_rig",
    "describe_proposal",
    "push",
    "record",
    "read_journal",
]

DEFAULT_PORT = 47011


class RigRefused(RefusedError):
    """The rig answered with a NACK.

    Attributes
    ----------
    code : str
        The reason code (``limit``, ``busy``, ...).
    detail : str
    """

    def __init__(self, code: str, detail: str):
        self.code, self.detail = code, detail
        super().__init__(f"rig refused ({code}): {detail}")


class RigTimeout(RefusedError):
    """No authenticated answer from the rig within the total timeout."""


def parse_address(text: str) -> tuple[str, int]:
    """``HOST[:PORT]`` to ``(host, port)``; the port defaults to 47011."""
    host, sep, port = str(text).rpartition(":")
    if not sep:
        host, port = str(text), str(DEFAULT_PORT)
    try:
        p = int(port)
        if not 0 < p < 65536:
            raise ValueError
    except ValueError:
        raise InputError(f"rig address {text!r}: port must be 1..65535") from None
    if not host:
        raise InputError(f"rig address {text!r}: no host")
    return host, p


# ---------------------------------------------------------------------- transport
class RigClient:
    """One link to a rig.

    Parameters
    ----------
    address : str or (str, int)
        ``HOST:PORT`` or a tuple.
    key : bytes
        The pre-shared key.
    link_id : int, optional
        This link's id (u32, not 0); random by default.
    timeout_s : float, optional
        Total time one request may take, retries included, s.
    retry_s : float, optional
        First wait before a retry, s (grows 1.5x per retry up to 1 s).
    """

    def __init__(self, address, key: bytes, *, link_id: int | None = None, timeout_s: float = 5.0,
                 retry_s: float = 0.2):
        self.address = parse_address(address) if isinstance(address, str) else tuple(address)
        self._key = bytes(key)
        self.link_id = link_id if link_id else 1 + secrets.randbelow(2**32 - 1)
        self.timeout_s = float(timeout_s)
        self.retry_s = float(retry_s)
        self._seq = 0
        self.attempts = 0
        self.ignored = 0
        # Stream datagrams that arrive while a request waits for its ack are kept here
        # for :meth:`summaries`, so renewing a subscription loses nothing.
        self._stash: deque = deque(maxlen=4096)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            # connect(): the kernel drops datagrams from anyone but the rig's address.
            self.sock.connect(self.address)
        except OSError as exc:
            self.sock.close()
            raise InputError(f"rig address {self.address[0]}:{self.address[1]}: {exc.strerror or exc}") from None

    def close(self) -> None:
        self.sock.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def _next_seq(self) -> int:
        # Wall-clock based, so a restarted client with the same link id stays above
        # the sequence numbers the rig has already seen.
        self._seq = max(self._seq + 1, time.time_ns())
        return self._seq

    def _recv(self, deadline: float) -> P.Frame | None:
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            return None
        self.sock.settimeout(remaining)
        try:
            data = self.sock.recv(65536)
        except socket.timeout:
            return None
        except ConnectionRefusedError:  # ICMP: nothing listens (yet); wait out the attempt
            time.sleep(min(max(deadline - time.monotonic(), 0.0), 0.05))
            return P.Frame(P.MsgType.SUMMARY, -1, 0, 0, {})
        try:
            frame = P.decode(self._key, data)
        except P.ProtocolError:
            self.ignored += 1
            return P.Frame(P.MsgType.SUMMARY, -1, 0, 0, {})
        return frame

    def request(self, mtype: P.MsgType, payload: dict, *, timeout_s: float | None = None) -> dict:
        """Send one request and return the ACK payload.

        Retries with a fresh sequence number each time; accepts the answer to any of
        its own attempts (a late ack of the first attempt is as good as the last).

        Raises
        ------
        RigRefused
            A NACK other than a transient one (replay of a duplicate, rate).
        RigTimeout
            No answer within the total timeout.
        """
        total = self.timeout_s if timeout_s is None else float(timeout_s)
        deadline = time.monotonic() + total
        wait = self.retry_s
        sent: set[int] = set()
        last_nack = None
        while True:
            seq = self._next_seq()
            sent.add(seq)
            data = P.encode(self._key, P.Frame(mtype, self.link_id, seq, time.time_ns(), payload))
            self.attempts += 1
            try:
                self.sock.send(data)
            except ConnectionRefusedError:
                pass
            resend_at = min(time.monotonic() + wait, deadline)
            while True:
                frame = self._recv(resend_at)
                if frame is None:
                    break
                if frame.type == P.MsgType.SUMMARY and frame.link_id == 0:
                    self._stash.append(frame)
                    continue
                if (frame.link_id != 0 or frame.type not in (P.MsgType.ACK, P.MsgType.NACK)
                        or frame.payload.get("re") not in sent
                        or frame.payload.get("re_link") != self.link_id):
                    continue  # not an answer to this request (stream, stale ack, noise)
                if frame.type == P.MsgType.ACK:
                    return frame.payload
                code = str(frame.payload.get("reason", "unknown"))
                detail = str(frame.payload.get("detail", ""))
                if code == "replay" and "command id" not in detail:
                    last_nack = (code, detail)  # a duplicated datagram of ours; retry fresh
                    break
                if code == "rate":
                    last_nack = (code, detail)
                    time.sleep(min(wait, max(deadline - time.monotonic(), 0.0)))
                    break
                raise RigRefused(code, detail)
            if time.monotonic() >= deadline:
                extra = f" (last answer: {last_nack[0]}: {last_nack[1]})" if last_nack else ""
                raise RigTimeout(f"no answer from rig {self.address[0]}:{self.address[1]} within "
                                 f"{total:g} s after {len(sent)} attempts{extra}")
            wait = min(wait * 1.5, 1.0)

    # ------------------------------------------------------------------ commands
    def status(self) -> "RigStatus":
        """The rig's state report."""
        return RigStatus.from_payload(self.request(P.MsgType.STATUS, {}))

    def set_controls(self, mode: str, gamma_deg, *, thrust_compensation: bool | None = None,
                     command_id: str | None = None) -> dict:
        """Send new controls; returns the ACK (``controls`` applied now, ``target``, ...)."""
        payload = {"command_id": command_id or secrets.token_hex(8), "mode": mode,
                   "gamma_deg": [float(v) for v in gamma_deg]}
        if thrust_compensation is not None:
            payload["thrust_compensation"] = bool(thrust_compensation)
        return self.request(P.MsgType.SET_CONTROLS, payload)

    def heartbeat(self, watchdog: bool = True) -> dict:
        """Keep the rig's watchdog fed (``watchdog=False`` disarms it)."""
        return self.request(P.MsgType.HEARTBEAT, {"watchdog": bool(watchdog)})

    def stop(self) -> "RigStatus":
        """All dynamic inputs to zero at once."""
        return RigStatus.from_payload(self.request(P.MsgType.STOP, {}))

    def fetch(self, name: str, size: int, sha256: str, out_path) -> str:
        """Fetch a recording from the rig in chunks into ``out_path`` (verified, atomic)."""
        out_path = os.fspath(out_path)
        tmp = f"{out_path}.part{os.getpid()}"
        h = hashlib.sha256()
        offset = 0
        try:
            with open(tmp, "wb") as fh:
                while offset < size:
                    ack = self.request(P.MsgType.FETCH, {"name": name, "offset": offset, "length": 8192})
                    chunk = base64.b64decode(ack.get("data", ""), validate=True)
                    if ack.get("offset") != offset or not chunk:
                        raise RefusedError(f"rig sent a bad chunk of {name} at offset {offset}")
                    fh.write(chunk)
                    h.update(chunk)
                    offset += len(chunk)
                fh.flush()
                os.fsync(fh.fileno())
            if offset != size or h.hexdigest() != sha256:
                raise RefusedError(f"fetched {name} does not match the rig's sha256/size "
                                   f"({offset} of {size} bytes)")
            os.replace(tmp, out_path)
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)
        return out_path

    def subscribe(self, lease_s: float = 10.0) -> dict:
        """Subscribe this link to the per-revolution stream (renew before the lease ends)."""
        return self.request(P.MsgType.SUBSCRIBE, {"lease_s": float(lease_s)})

    def summaries(self, duration_s: float | None = None, lease_s: float = 10.0):
        """Yield per-revolution summaries from the stream, renewing the subscription.

        Each item is the SUMMARY payload (``rev``, ``k``, ``signals``, ``h1``, ``hN``,
        ``settled``, ...) plus ``lost``: stream datagrams missed since the previous one.
        Stops after ``duration_s`` (forever if None); unsubscribes on exit.
        """
        self.subscribe(lease_s)
        end = None if duration_s is None else time.monotonic() + duration_s
        renew = time.monotonic() + lease_s / 3
        last_k, last_seq = None, 0
        try:
            while end is None or time.monotonic() < end:
                now = time.monotonic()
                if now >= renew:
                    self.subscribe(lease_s)
                    renew = now + lease_s / 3
                stop_at = min(renew, end) if end is not None else renew
                frame = self._stash.popleft() if self._stash else self._recv(stop_at)
                if frame is None or frame.type != P.MsgType.SUMMARY or frame.link_id != 0:
                    continue
                if frame.seq <= last_seq or frame.payload.get("link") != self.link_id:
                    continue  # a replayed or foreign summary
                last_seq = frame.seq
                k = frame.payload.get("k", 0)
                item = dict(frame.payload)
                item["lost"] = 0 if last_k is None else max(k - last_k - 1, 0)
                last_k = k
                yield item
        finally:
            try:
                self.request(P.MsgType.SUBSCRIBE, {"lease_s": 0}, timeout_s=min(self.timeout_s, 1.0))
            except (RefusedError, OSError):
                pass


@dataclass
class RigStatus:
    """What a rig reports about itself.

    Attributes
    ----------
    controls : dict
        Applied now, in the TEDAS header ``controls`` form.
    target : dict
        Where the slew limit is taking them.
    counters : dict
        ``{"accepted": {type: n}, "refused": {reason: n}}``.
    raw : dict
        The whole state report.
    """

    controls: dict
    target: dict
    counters: dict
    raw: dict = field(default_factory=dict)

    @classmethod
    def from_payload(cls, payload: dict) -> "RigStatus":
        raw = {k: v for k, v in payload.items() if k not in ("re", "re_link")}
        return cls(raw.get("controls", {}), raw.get("target", {}), raw.get("counters", {}), raw)

    def to_json(self) -> dict:
        """``{"controls": ..., "counters": ..., ...}`` as ``rig status --json`` prints it."""
        out = {"controls": self.controls, "counters": self.counters}
        out.update({k: v for k, v in self.raw.items() if k not in out})
        return out


# ---------------------------------------------------------------------- journal
class Journal:
    """An append-only journal of JSON lines, each fsynced before the call returns.

    Parameters
    ----------
    path : str or os.PathLike
    """

    def __init__(self, path):
        self.path = os.fspath(path)

    def append(self, event: str, **fields) -> dict:
        """Append one event line (with ``time_utc``) and fsync it."""
        entry = {"time_utc": _utc_now(), "event": event, **fields}
        line = (json.dumps(entry, sort_keys=True, separators=(",", ":"), default=str) + "\n").encode()
        new = not os.path.exists(self.path)
        fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o600)
        try:
            # One write of one whole line: a killed client leaves whole lines only.
            os.write(fd, line)
            os.fsync(fd)
        finally:
            os.close(fd)
        if new:
            _fsync_dir(os.path.dirname(os.path.abspath(self.path)))
        return entry


def _fsync_dir(path: str) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def read_journal(path) -> list[dict]:
    """Read a journal; a torn last line (a crash mid-write) is reported, not hidden.

    Raises
    ------
    FormatError
        A line that is not a JSON object.
    """
    out = []
    with open(path, "rb") as fh:
        lines = fh.read().split(b"\n")
    if lines and lines[-1] == b"":
        lines.pop()
    for i, line in enumerate(lines, 1):
        try:
            entry = json.loads(line)
        except ValueError:
            raise FormatError(f"journal line {i} is not JSON (torn write?)", os.fspath(path),
                              fault="journal_line") from None
        if not isinstance(entry, dict):
            raise FormatError(f"journal line {i} is not an object", os.fspath(path), fault="journal_line")
        out.append(entry)
    return out


def _utc_now() -> str:
    t = time.time()
    return time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(t)) + f".{int(t % 1 * 1000):03d}Z"


# ---------------------------------------------------------------------- proposals
@dataclass
class Proposal:
    """A proposal file (format ``hhcctl-proposal`` v1), checked.

    Attributes
    ----------
    path : str
    doc : dict
        The whole document.
    mode : str
        ``"tracking"`` or ``"hhc"``.
    gamma_deg, gamma_prev_deg : list of float
    labels : list of str
    sha256 : str
        The integrity hash (verified).
    thrust_compensation : bool
    tmatrix_check : str
        ``"verified"``, ``"not present"`` or ``"not referenced"``.
    """

    path: str
    doc: dict
    mode: str
    gamma_deg: list
    gamma_prev_deg: list
    labels: list
    sha256: str
    thrust_compensation: bool
    tmatrix_check: str = "not referenced"


def _numbers(value, what: str, path: str) -> list[float]:
    if not isinstance(value, list) or not value:
        raise FormatError(f"{what} must be a non-empty list of numbers", path, fault=what)
    out = []
    for v in value:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise FormatError(f"{what} holds a non-finite or non-numeric value", path, fault=what)
        out.append(float(v))
    return out


def _check_own_limits(mode, gamma, prev, limits, path) -> None:
    delta = limits.get("delta_deg")
    if isinstance(delta, bool) or not isinstance(delta, (int, float)) or not delta > 0:
        raise FormatError("limits.delta_deg must be a positive number", path, fault="limits")
    constraint = limits.get("constraint", "l1")
    if constraint not in ("l1", "circle", "box"):
        raise FormatError(f"limits.constraint {constraint!r} is not l1, circle or box", path, fault="limits")
    if mode == "tracking":
        for b, v in enumerate(gamma, 1):
            if abs(v) > delta + LIMIT_TOL_DEG:
                raise RefusedError(f"offset of blade {b} is {v:+.4f} deg, beyond the proposal's own "
                                   f"limit {delta:g} deg", path)
    else:
        for i, n in enumerate(HHC_HARMONICS):
            value = hhc_form(gamma[2 * i], gamma[2 * i + 1], constraint)
            if value > delta + LIMIT_TOL_DEG:
                raise RefusedError(f"{n}/rev HHC {constraint} amplitude {value:.4f} deg, beyond the "
                                   f"proposal's own limit {delta:g} deg", path)
    step = limits.get("max_step_deg")
    if step is not None:
        if isinstance(step, bool) or not isinstance(step, (int, float)) or not step > 0:
            raise FormatError("limits.max_step_deg must be a positive number or null", path, fault="limits")
        worst = max(abs(a - b) for a, b in zip(gamma, prev))
        if worst > step + LIMIT_TOL_DEG:
            raise RefusedError(f"step of {worst:.4f} deg from gamma_prev exceeds the proposal's own "
                               f"max step {step:g} deg", path)


def _check_referenced_file(doc: dict, key: str, base: str, path: str) -> str:
    ref = doc.get(key)
    if not isinstance(ref, dict) or not ref.get("path"):
        return "not referenced"
    want = ref.get("sha256")
    candidates = [ref["path"]] if os.path.isabs(ref["path"]) else [os.path.join(base, ref["path"]), ref["path"]]
    for cand in candidates:
        if os.path.isfile(cand):
            if not isinstance(want, str) or file_sha256(cand) != want.lower():
                raise RefusedError(f"{key} file {cand} does not match the sha256 the proposal was made "
                                   "with", path)
            return "verified"
    return "not present"


def load_proposal(path) -> Proposal:
    """Load and verify a proposal file.

    Checks, in order: JSON object, ``format``/``version``, integrity hash, mode and
    vector lengths, the proposal's own limits (``delta_deg`` in its constraint form,
    ``max_step_deg`` from ``gamma_prev_deg``), and the sha256 of the T-matrix (and
    recording) files it came from when those files are present here.

    Raises
    ------
    FormatError
        Not a proposal file, or a field of the wrong kind.
    RefusedError
        Integrity or limit check failed.
    """
    path = os.fspath(path)
    try:
        with open(path, "rb") as fh:
            doc = json.loads(fh.read().decode("utf-8"))
    except FileNotFoundError:
        raise InputError("proposal file not found", path) from None
    except (UnicodeDecodeError, ValueError) as exc:
        raise FormatError(f"not JSON: {exc}", path, fault="json") from None
    if not isinstance(doc, dict):
        raise FormatError("not a JSON object", path, fault="json")
    if doc.get("format") != "hhcctl-proposal" or doc.get("version") != 1:
        raise FormatError("not an hhcctl-proposal version 1 file", path, fault="format")
    integ = doc.get("integrity")
    if not isinstance(integ, dict) or not isinstance(integ.get("sha256"), str):
        raise FormatError("integrity.sha256 missing", path, fault="integrity")
    sha = canonical_sha256(doc)
    if not secrets.compare_digest(sha, integ["sha256"].lower()):
        raise RefusedError("integrity check failed: the proposal was changed after it was made", path)
    mode = doc.get("mode")
    if mode not in ("tracking", "hhc"):
        raise FormatError(f"mode {mode!r} is not tracking or hhc", path, fault="mode")
    gamma = _numbers(doc.get("gamma_deg"), "gamma_deg", path)
    prev = _numbers(doc.get("gamma_prev_deg"), "gamma_prev_deg", path)
    if mode == "hhc" and len(gamma) != 8:
        raise FormatError(f"hhc gamma_deg has {len(gamma)} values, expected 8", path, fault="gamma_deg")
    if len(prev) != len(gamma):
        raise FormatError("gamma_prev_deg and gamma_deg differ in length", path, fault="gamma_prev_deg")
    labels = doc.get("labels") or []
    if not isinstance(labels, list) or (labels and len(labels) != len(gamma)):
        raise FormatError("labels must list one name per gamma_deg value", path, fault="labels")
    limits = doc.get("limits")
    if not isinstance(limits, dict):
        raise FormatError("limits missing", path, fault="limits")
    _check_own_limits(mode, gamma, prev, limits, path)
    thrust = doc.get("thrust") if isinstance(doc.get("thrust"), dict) else {}
    comp = thrust.get("compensation", False)
    if not isinstance(comp, bool):
        raise FormatError("thrust.compensation must be true or false", path, fault="thrust")
    base = os.path.dirname(os.path.abspath(path))
    tcheck = _check_referenced_file(doc, "tmatrix", base, path)
    _check_referenced_file(doc, "recording", base, path)
    if not labels:
        labels = ([f"dtheta_0{b}" for b in range(1, len(gamma) + 1)] if mode == "tracking"
                  else [f"theta_{n}{cs}" for n in HHC_HARMONICS for cs in "cs"])
    return Proposal(path, doc, mode, gamma, prev, [str(x) for x in labels], sha, comp, tcheck)


def _rig_gamma(mode: str, controls: dict) -> list[float]:
    if mode == "tracking":
        return [float(v) for v in controls.get("offsets_deg", [])]
    hhc = controls.get("hhc_deg", {})
    return [float(v) for n in HHC_HARMONICS for v in hhc.get(n, (0.0, 0.0))]


def check_proposal_against_rig(proposal: Proposal, status: RigStatus) -> None:
    """Refuse a proposal the rig would refuse: size, rig limits, rig max step.

    Raises
    ------
    RefusedError
    """
    lim = status.raw.get("limits", {})
    nb = status.raw.get("n_blades", len(status.controls.get("offsets_deg", [])))
    g = proposal.gamma_deg
    if proposal.mode == "tracking":
        if len(g) != nb:
            raise RefusedError(f"proposal has {len(g)} blade offsets, the rig has {nb} blades", proposal.path)
        m = lim.get("tracking_max_offset_deg")
        for b, v in enumerate(g, 1):
            if m is not None and abs(v) > m + LIMIT_TOL_DEG:
                raise RefusedError(f"offset of blade {b} is {v:+.4f} deg, beyond the rig's limit {m:g} deg",
                                   proposal.path)
    else:
        m, form = lim.get("hhc_max_deg"), lim.get("hhc_constraint", "l1")
        for i, n in enumerate(HHC_HARMONICS):
            value = hhc_form(g[2 * i], g[2 * i + 1], form)
            if m is not None and value > m + LIMIT_TOL_DEG:
                raise RefusedError(f"{n}/rev HHC {form} amplitude {value:.4f} deg, beyond the rig's limit "
                                   f"{m:g} deg", proposal.path)
    step = lim.get("max_step_deg") or 0
    target = _rig_gamma(proposal.mode, status.target or status.controls)
    if step > 0 and len(target) == len(g):
        worst = max(abs(a - b) for a, b in zip(g, target))
        if worst > step + LIMIT_TOL_DEG:
            raise RefusedError(f"step of {worst:.4f} deg from the rig's controls exceeds the rig's max "
                               f"step {step:g} deg", proposal.path)


def describe_proposal(proposal: Proposal, status: RigStatus | None = None) -> str:
    """The text the operator sees before approving a push."""
    d = proposal.doc
    lim = d.get("limits", {})
    now = _rig_gamma(proposal.mode, status.controls) if status else None
    kind = "blade offsets" if proposal.mode == "tracking" else "HHC coefficients"
    lines = [f"Proposal {proposal.path}  (sha256 {proposal.sha256[:16]}, created {d.get('created_utc', '?')})",
             f"Mode: {proposal.mode} ({kind}, deg)",
             f"  {'':14s}{'rig now':>10s}{'replaces':>10s}{'proposed':>10s}"]
    for i, label in enumerate(proposal.labels):
        rig = f"{now[i]:+10.4f}" if now and i < len(now) else f"{'?':>10s}"
        lines.append(f"  {label:14s}{rig}{proposal.gamma_prev_deg[i]:+10.4f}{proposal.gamma_deg[i]:+10.4f}")
    if now and len(now) == len(proposal.gamma_prev_deg) and \
            max(abs(a - b) for a, b in zip(now, proposal.gamma_prev_deg)) > 1e-6:
        lines.append("  WARNING: the rig's controls differ from those the proposal was computed from")
    pred = d.get("predicted") if isinstance(d.get("predicted"), dict) else {}
    red = pred.get("reduction_pct")
    lines.append(f"Predicted reduction: {red:.1f} %" if isinstance(red, (int, float)) else
                 "Predicted reduction: not given")
    step = lim.get("max_step_deg")
    lines.append(f"Limits: delta {lim.get('delta_deg')} deg ({lim.get('constraint', 'l1')})"
                 + (f", max step {step} deg" if step is not None else ", no step limit"))
    active = d.get("active_constraints")
    if active:
        lines.append(f"Active constraints: {', '.join(map(str, active))}")
    thrust = d.get("thrust") if isinstance(d.get("thrust"), dict) else {}
    if thrust:
        ch = thrust.get("predicted_change_N")
        lines.append(f"Thrust: policy {thrust.get('policy', '?')}, compensation "
                     f"{'on' if proposal.thrust_compensation else 'off'}"
                     + (f", predicted change {ch:+.1f} N" if isinstance(ch, (int, float)) else ""))
    lines.append(f"T matrix: {(d.get('tmatrix') or {}).get('path', '-')} (sha256 {proposal.tmatrix_check})")
    if status:
        rl = status.raw.get("limits", {})
        lines.append(f"Rig limits: tracking {rl.get('tracking_max_offset_deg')} deg, HHC "
                     f"{rl.get('hhc_max_deg')} deg ({rl.get('hhc_constraint')}), slew "
                     f"{rl.get('slew_deg_per_s')} deg/s")
    return "\n".join(lines)


# ---------------------------------------------------------------------- push / record
@dataclass
class PushResult:
    """The outcome of one push.

    Attributes
    ----------
    applied : bool
        The rig acknowledged the command (``duplicate`` if it had seen it before).
    declined : bool
        The operator said no; nothing was sent.
    command_id, proposal_sha256 : str
    controls, target : dict
        What the rig applies now and where it is ramping to (header ``controls`` form).
    ramping : bool
    duplicate : bool
    journal : str
    """

    applied: bool
    declined: bool
    command_id: str
    proposal_sha256: str
    controls: dict = field(default_factory=dict)
    target: dict = field(default_factory=dict)
    ramping: bool = False
    duplicate: bool = False
    journal: str = ""


def push(client: RigClient, proposal: Proposal | str, *, operator: str, journal: Journal | str,
         confirm=None, command_id: str | None = None) -> PushResult:
    """Show, approve and send a proposal; journal every step.

    Parameters
    ----------
    client : RigClient
    proposal : Proposal or path
    operator : str
        Who approves (journaled).
    journal : Journal or path
    confirm : callable(text) -> bool, optional
        Shows the description and returns the operator's answer; None approves
        (``--yes``).
    command_id : str, optional
        Defaults to ``<proposal sha256[:12]>-<random>``; every retry of this push uses it.

    Returns
    -------
    PushResult

    Raises
    ------
    RefusedError
        A local check failed, or the rig refused (journaled as ``refused``);
        :class:`RigTimeout` when no ack arrived (journaled as ``failed``: the command
        may have been applied; ``rig status`` shows ``last_command_id``).
    """
    journal = journal if isinstance(journal, Journal) else Journal(journal)
    ppath = proposal.path if isinstance(proposal, Proposal) else os.fspath(proposal)
    try:
        prop = proposal if isinstance(proposal, Proposal) else load_proposal(proposal)
    except (InputError, RefusedError) as exc:
        journal.append("refused", stage="local", operator=operator, proposal=ppath, reason=str(exc))
        raise
    cid = command_id or f"{prop.sha256[:12]}-{secrets.token_hex(4)}"
    base = {"operator": operator, "proposal": prop.path, "proposal_sha256": prop.sha256,
            "command_id": cid, "mode": prop.mode, "rig": "%s:%d" % client.address}
    try:
        status = client.status()
    except RefusedError as exc:
        journal.append("failed", stage="status", reason=str(exc), **base)
        raise
    try:
        check_proposal_against_rig(prop, status)
    except RefusedError as exc:
        journal.append("refused", stage="rig-limits", reason=str(exc), **base)
        raise
    text = describe_proposal(prop, status)
    journal.append("shown", gamma_deg=prop.gamma_deg, replaces_deg=_rig_gamma(prop.mode, status.controls), **base)
    approved = True if confirm is None else bool(confirm(text))
    if not approved:
        journal.append("declined", **base)
        return PushResult(False, True, cid, prop.sha256, status.controls, status.target, journal=journal.path)
    journal.append("approved", auto=confirm is None, **base)
    try:
        ack = client.set_controls(prop.mode, prop.gamma_deg, thrust_compensation=prop.thrust_compensation,
                                  command_id=cid)
    except RigRefused as exc:
        journal.append("refused", stage="rig", code=exc.code, reason=exc.detail, **base)
        raise
    except RefusedError as exc:
        journal.append("failed", stage="send", reason=str(exc), **base)
        raise RigTimeout(f"{exc}; the command ({cid}) may or may not have been applied: check "
                         "`hhcctl rig status` (last_command_id); re-pushing is a new command") from None
    answer = {k: ack.get(k) for k in ("controls", "target", "ramping", "duplicate", "ramp_s")}
    journal.append("applied", answer=answer, **base)
    return PushResult(True, False, cid, prop.sha256, ack.get("controls", {}), ack.get("target", {}),
                      bool(ack.get("ramping")), bool(ack.get("duplicate")), journal.path)


@dataclass
class RecordResult:
    """A recording made by the rig and fetched here.

    Attributes
    ----------
    path : str
        Local copy (sha256 verified).
    name, sha256 : str
        The rig's file name and hash.
    size, revolutions : int
    settled : bool
        False when the rig recorded after its settle timeout (flagged).
    test_point, record_id : str
    """

    path: str
    name: str
    sha256: str
    size: int
    revolutions: int
    settled: bool
    test_point: str
    record_id: str


def record(client: RigClient, revs: int, test_point: str, out_path, *, timeout_s: float | None = None,
           poll_s: float = 0.05, record_id: str | None = None) -> RecordResult:
    """Ask the rig to record ``revs`` revolutions as ``test_point`` and fetch the file.

    Parameters
    ----------
    client : RigClient
    revs : int
    test_point : str
    out_path : path
        Where the fetched ``.tdx`` goes.
    timeout_s : float, optional
        Total wait for the recording (default: 60 s plus twice its real-time length).
    poll_s : float, optional
    record_id : str, optional
        Re-using an id re-attaches to that recording (idempotent).
    """
    rid = record_id or secrets.token_hex(8)
    total = 60.0 + 2.0 * revs / 17.5 if timeout_s is None else float(timeout_s)
    deadline = time.monotonic() + total
    payload = {"record_id": rid, "revs": int(revs), "test_point": str(test_point)}
    while True:
        ack = client.request(P.MsgType.RECORD, payload)
        if ack.get("state") == "done":
            break
        if ack.get("state") == "failed":
            raise RefusedError(f"rig recording {rid} failed: {ack.get('error', 'unknown')}")
        if time.monotonic() >= deadline:
            raise RigTimeout(f"rig recording {rid} not done within {total:g} s (state {ack.get('state')})")
        time.sleep(poll_s)
    path = client.fetch(ack["name"], int(ack["size"]), ack["sha256"], out_path)
    return RecordResult(path, ack["name"], ack["sha256"], int(ack["size"]), int(ack["revolutions"]),
                        bool(ack.get("settled", True)), str(test_point), rid)

