"""Client-side MAVLink session: one ground station (or test, or script) talking to one vehicle.

``Connection`` wraps a ``protocol.links`` link and a target system. It is pumped, not
threaded: ``pump()`` drains the link without blocking, keeps the newest message of every
type in ``latest``, queues messages from the target for ``recv()``, and feeds the active
*transactions*. A transaction is a small state machine for one request/response exchange
(a COMMAND_LONG and its COMMAND_ACK, a mission upload, a parameter set...) whose retries
are driven by the clock ``now``; ``pump()`` calls its ``poll``.

Two ways to use it:

* blocking, for scripts and tests: ``conn.command_long(...)``, ``mission.upload(conn, ...)``,
  ``params.get(conn, ...)`` start a transaction and wait on the link's file descriptor
  until it is done (``Connection.run``);
* non-blocking, for a caller with its own loop (the ground station's lockstep mission
  runner acts inside a simulation tick): ``tx = conn.start(CommandTransaction(...))``,
  then ``conn.pump()`` once per tick and look at ``tx.done`` / ``tx.result`` /
  ``tx.error``. Pass ``now=`` (e.g. simulation time) for the retry clock; the blocking
  helpers additionally bound their wait by the wall clock so they can never hang.

Filtering: only messages whose source system is the target are seen at all; those a
transaction consumed (its COMMAND_ACK, the MISSION_REQUESTs of an upload...) are not
queued for ``recv()``; messages addressed (``target_system``/``target_component``) to
somebody else are queued but transactions ignore them (``addressed_to_me``).
"""

from __future__ import annotations

import collections
import logging
import math
import select
import time
from typing import Any, Callable, Deque, Iterable, Optional, Union

from pymavlink.dialects.v20 import common as mavlink

log = logging.getLogger(__name__)

MAV_COMP_ID_MISSIONPLANNER = 190
MAV_RESULT_IN_PROGRESS = mavlink.MAV_RESULT_IN_PROGRESS

Matcher = Union[str, Iterable[str], Callable[[Any], bool]]


class CommandTimeout(TimeoutError):
    """A command got no (final) COMMAND_ACK from the vehicle."""


def command_name(cmd: int) -> str:
    """MAV_CMD_* name of ``cmd`` (or the bare number if the dialect does not know it)."""
    entry = mavlink.enums["MAV_CMD"].get(cmd)
    return entry.name if entry is not None else f"MAV_CMD {cmd}"


def result_name(result: int) -> str:
    """MAV_RESULT_* name of a COMMAND_ACK result."""
    entry = mavlink.enums["MAV_RESULT"].get(result)
    return entry.name if entry is not None else f"MAV_RESULT {result}"


def _matcher(what: Matcher) -> Callable[[Any], bool]:
    if callable(what):
        return what
    names = {what} if isinstance(what, str) else set(what)
    return lambda m: m.get_type() in names


class Transaction:
    """One client-side request/response exchange, driven by ``Connection.pump``.

    Subclasses implement ``begin`` (send the first request), ``on_message`` (react to a
    message from the target) and ``on_poll`` (timers: resend, give up), and end with
    ``finish(result)`` or ``fail(exception)``.
    """

    #: an upper bound on how long the exchange may take, for ``Connection.run``'s
    #: wall-clock safety net (subclasses set it from their own timeouts)
    max_duration: float = 30.0

    def __init__(self) -> None:
        self.conn: Optional["Connection"] = None
        self.done = False
        self.result: Any = None
        self.error: Optional[BaseException] = None
        self.statustexts: list[str] = []  # STATUSTEXTs from the target during the exchange
        self._text_id = 0

    # -- driven by the connection ---------------------------------------------
    def start(self, conn: "Connection") -> None:
        self.conn = conn
        self.begin(conn.now())

    def feed(self, msg) -> bool:
        """Give ``msg`` to the exchange; True if it consumed it (not queued for recv())."""
        if self.done:
            return False
        if msg.get_type() == "STATUSTEXT":
            text = msg.text if isinstance(msg.text, str) else bytes(msg.text).decode("ascii", "replace")
            tid = getattr(msg, "id", 0)
            if tid and getattr(msg, "chunk_seq", 0) > 0 and self._text_id == tid and self.statustexts:
                self.statustexts[-1] += text  # a MAVLink 2 continuation chunk
            else:
                self.statustexts.append(text)
            self._text_id = tid
        return bool(self.on_message(msg))

    def poll(self, now: float) -> None:
        if not self.done:
            self.on_poll(now)

    # -- to override -------------------------------------------------------------
    def begin(self, now: float) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    def on_message(self, msg) -> Optional[bool]:  # pragma: no cover - abstract
        """React to a message from the target; return True if it was this exchange's."""
        raise NotImplementedError

    def on_poll(self, now: float) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    # -- ending ----------------------------------------------------------------
    def finish(self, result: Any = None) -> None:
        self.done, self.result = True, result

    def fail(self, error: BaseException) -> None:
        self.done, self.error = True, error

    def vehicle_said(self) -> str:
        """The vehicle's STATUSTEXTs seen during the exchange, for error messages."""
        return f" (vehicle said: {'; '.join(self.statustexts)})" if self.statustexts else ""


class CommandTransaction(Transaction):
    """COMMAND_LONG / COMMAND_INT with retries and COMMAND_ACK handling (command protocol).

    The command is resent every ``timeout`` seconds, up to ``retries`` times
    (COMMAND_LONG's ``confirmation`` counts the resends, as the spec asks). A
    MAV_RESULT_IN_PROGRESS ack stops the resending (the vehicle has it) and the
    transaction then waits up to ``in_progress_timeout`` after the latest progress ack
    for the final one. Result: the final MAV_RESULT; ``progress`` holds the last
    progress percentage reported.
    """

    def __init__(self, command: int, params: Iterable[float] = (), *, use_int: bool = False,
                 frame: int = mavlink.MAV_FRAME_GLOBAL_INT, timeout: float = 0.5,
                 retries: int = 4, in_progress_timeout: float = 10.0) -> None:
        super().__init__()
        p = list(params)
        if len(p) > 7:
            raise ValueError(f"{command_name(command)}: at most 7 parameters, got {len(p)}")
        self.command = int(command)
        self.params = p + [0.0] * (7 - len(p))
        self.use_int = use_int
        self.frame = frame
        self.timeout = timeout
        self.retries = retries
        self.in_progress_timeout = in_progress_timeout
        self.max_duration = timeout * (retries + 1) + in_progress_timeout + 1.0
        self.attempts = 0
        self.progress: Optional[int] = None
        self._sent_at = 0.0
        self._in_progress_at: Optional[float] = None

    def _send(self, now: float) -> None:
        c = self.conn
        p = self.params
        if self.use_int:
            # x/y are integers (degE7 or metres*1e4); INT32_MAX means "unset" in COMMAND_INT
            x = int(p[4]) if math.isfinite(p[4]) else 2**31 - 1
            y = int(p[5]) if math.isfinite(p[5]) else 2**31 - 1
            msg = mavlink.MAVLink_command_int_message(
                c.target_system, c.target_component, self.frame, self.command, 0, 0,
                p[0], p[1], p[2], p[3], x, y, p[6])
        else:
            msg = mavlink.MAVLink_command_long_message(
                c.target_system, c.target_component, self.command, min(self.attempts, 255),
                *p)
        c.send(msg)
        self.attempts += 1
        self._sent_at = now

    def begin(self, now: float) -> None:
        self._send(now)

    def on_message(self, msg) -> bool:
        if msg.get_type() != "COMMAND_ACK" or msg.command != self.command:
            return False
        if not self.conn.addressed_to_me(msg):
            return False
        if msg.result == MAV_RESULT_IN_PROGRESS:
            self.progress = msg.progress
            self._in_progress_at = self.conn.now()
            return True
        self.finish(int(msg.result))
        return True

    def on_poll(self, now: float) -> None:
        kind = "COMMAND_INT" if self.use_int else "COMMAND_LONG"
        name = f"{kind} {command_name(self.command)} ({self.command}) to system {self.conn.target_system}"
        if self._in_progress_at is not None:
            if now - self._in_progress_at > self.in_progress_timeout:
                self.fail(CommandTimeout(
                    f"{name}: IN_PROGRESS (last progress {self.progress}) but no final COMMAND_ACK "
                    f"within {self.in_progress_timeout:g} s"))
            return
        if now - self._sent_at >= self.timeout:
            if self.attempts > self.retries:
                self.fail(CommandTimeout(
                    f"{name}: no COMMAND_ACK after {self.attempts} attempts "
                    f"({self.attempts * self.timeout:g} s)"))
            else:
                self._send(now)


class Connection:
    """A client-side MAVLink session with one vehicle (``target_system``).

    ``source_system``/``source_component`` are written into the link's codec: the
    connection owns its link. Replies go to the peer the target was last heard from,
    or to the link's default peer(s) before that.
    """

    def __init__(self, link, target_system: int, target_component: int = 1,
                 source_system: int = 255, source_component: int = MAV_COMP_ID_MISSIONPLANNER,
                 now: Callable[[], float] = time.monotonic, queue_size: int = 1000) -> None:
        self.link = link
        self.target_system = int(target_system)
        self.target_component = int(target_component)
        self.source_system = int(source_system)
        self.source_component = int(source_component)
        link.codec.srcSystem = self.source_system
        link.codec.srcComponent = self.source_component
        self.now = now
        self.peer = None
        self.latest: dict[str, Any] = {}
        self.queue: Deque[Any] = collections.deque(maxlen=queue_size)
        self.transactions: list[Transaction] = []
        self.last_heartbeat: Optional[float] = None  # now() when the target's last arrived
        self.dropped_other_systems = 0

    # -- sending ----------------------------------------------------------------
    def send(self, msg) -> None:
        """Send ``msg`` to the vehicle (its last known address, else the link default)."""
        self.link.send(msg, self.peer)

    def heartbeat(self) -> None:
        """Send a GCS HEARTBEAT (MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID), as a GCS does at 1 Hz."""
        self.send(mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE, 3))

    # -- receiving ----------------------------------------------------------------
    def addressed_to_me(self, msg) -> bool:
        """False if ``msg`` carries target fields naming another system or component."""
        ts = getattr(msg, "target_system", 0)
        if ts not in (0, self.source_system):
            return False
        tc = getattr(msg, "target_component", 0)
        return tc in (0, self.source_component)

    def pump(self) -> int:
        """Drain the link (non-blocking), dispatch, drive transaction timers.

        Returns the number of messages received from the target.
        """
        n = 0
        for msg, peer in self.link.recv():
            if msg.get_srcSystem() != self.target_system:
                self.dropped_other_systems += 1
                continue
            n += 1
            self.peer = peer
            mtype = msg.get_type()
            self.latest[mtype] = msg
            if mtype == "HEARTBEAT":
                self.last_heartbeat = self.now()
            consumed = False
            for tx in list(self.transactions):
                try:
                    consumed = tx.feed(msg) or consumed
                except Exception as exc:  # a transaction bug must not kill the session
                    log.exception("transaction %r failed on %s", tx, mtype)
                    tx.fail(exc)
            if not consumed:
                self.queue.append(msg)
        self._poll_transactions()
        return n

    def _poll_transactions(self) -> None:
        if not self.transactions:
            return
        now = self.now()
        for tx in list(self.transactions):
            try:
                tx.poll(now)
            except Exception as exc:
                log.exception("transaction %r failed in poll", tx)
                tx.fail(exc)
        self.transactions = [t for t in self.transactions if not t.done]

    def _wait_readable(self, timeout: float) -> None:
        if timeout <= 0:
            return
        try:
            select.select([self.link.fileno()], [], [], timeout)
        except (OSError, ValueError):  # closed link: behave like a timeout
            time.sleep(min(timeout, 0.01))

    def recv(self, timeout: float = 0.0) -> Optional[Any]:
        """Next message from the target system, waiting up to ``timeout`` s; None if none."""
        deadline = time.monotonic() + timeout
        while True:
            if self.queue:
                return self.queue.popleft()
            self.pump()
            if self.queue:
                return self.queue.popleft()
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            self._wait_readable(min(left, 0.05))

    def wait_for(self, what: Matcher, timeout: float = 1.0) -> Optional[Any]:
        """Next message from the target matching a type name, names, or a predicate.

        Like pymavlink's ``recv_match``: queued messages that do not match are consumed.
        Returns None on timeout.
        """
        match = _matcher(what)
        deadline = time.monotonic() + timeout
        while True:
            msg = self.recv(max(0.0, deadline - time.monotonic()))
            if msg is None:
                return None
            if match(msg):
                return msg

    def wait_heartbeat(self, timeout: float = 3.0) -> Optional[Any]:
        """Wait for a HEARTBEAT from the target (learning its address)."""
        return self.wait_for("HEARTBEAT", timeout)

    def is_alive(self, timeout: float = 3.0) -> bool:
        """True if the target's HEARTBEAT was heard within ``timeout`` s (``now`` clock)."""
        return self.last_heartbeat is not None and self.now() - self.last_heartbeat <= timeout

    # -- transactions ---------------------------------------------------------------
    def start(self, tx: Transaction) -> Transaction:
        """Begin ``tx``; it then advances on every ``pump()``."""
        tx.start(self)
        if not tx.done:
            self.transactions.append(tx)
        return tx

    def run(self, tx: Transaction, wall_timeout: Optional[float] = None) -> Any:
        """Start ``tx`` and pump until it is done; return its result or raise its error.

        ``wall_timeout`` (default: the transaction's ``max_duration`` plus a margin) bounds
        the wait by the wall clock even if ``now`` is a clock that does not advance.
        """
        self.start(tx)
        limit = wall_timeout if wall_timeout is not None else tx.max_duration + 2.0
        deadline = time.monotonic() + limit
        while not tx.done:
            left = deadline - time.monotonic()
            if left <= 0:
                tx.fail(TimeoutError(f"{type(tx).__name__} did not finish within {limit:g} s"))
                break
            self._wait_readable(min(left, 0.02))
            self.pump()
        if tx in self.transactions:
            self.transactions.remove(tx)
        if tx.error is not None:
            raise tx.error
        return tx.result

    # -- commands ------------------------------------------------------------------
    def start_command_long(self, cmd: int, *params: float, timeout: float = 0.5, retries: int = 4,
                           in_progress_timeout: float = 10.0) -> CommandTransaction:
        """Non-blocking COMMAND_LONG: returns the transaction (pump and check ``done``)."""
        return self.start(CommandTransaction(cmd, params, timeout=timeout, retries=retries,
                                             in_progress_timeout=in_progress_timeout))

    def command_long(self, cmd: int, *params: float, timeout: float = 0.5, retries: int = 4,
                     in_progress_timeout: float = 10.0) -> int:
        """Send COMMAND_LONG (up to 7 params), wait for the final COMMAND_ACK, return MAV_RESULT.

        Raises CommandTimeout naming the command when no ack arrives.
        """
        return self.run(CommandTransaction(cmd, params, timeout=timeout, retries=retries,
                                           in_progress_timeout=in_progress_timeout))

    def start_command_int(self, cmd: int, *params: float, frame: int = mavlink.MAV_FRAME_GLOBAL_INT,
                          timeout: float = 0.5, retries: int = 4,
                          in_progress_timeout: float = 10.0) -> CommandTransaction:
        """Non-blocking COMMAND_INT (params: p1..p4, x, y, z)."""
        return self.start(CommandTransaction(cmd, params, use_int=True, frame=frame, timeout=timeout,
                                             retries=retries, in_progress_timeout=in_progress_timeout))

    def command_int(self, cmd: int, *params: float, frame: int = mavlink.MAV_FRAME_GLOBAL_INT,
                    timeout: float = 0.5, retries: int = 4, in_progress_timeout: float = 10.0) -> int:
        """Send COMMAND_INT (params p1..p4, x:int, y:int, z), return the final MAV_RESULT.

        x/y are degE7 for global frames (metres*1e4 for local ones); a non-finite x or y is
        sent as INT32_MAX, the spec's "unset / use current".
        """
        return self.run(CommandTransaction(cmd, params, use_int=True, frame=frame, timeout=timeout,
                                           retries=retries, in_progress_timeout=in_progress_timeout))

    def close(self) -> None:
        self.link.close()
