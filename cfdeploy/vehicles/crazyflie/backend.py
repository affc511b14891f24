"""The cflib backend: a Crazyflie (real, over radio://, or virtual, over udp://) as a Backend.

It owns the link and nothing else: the flight loop (``cfdeploy.session.flight_loop``)
owns time and the safety machine owns every decision; its URI is checked
before anything is opened (``uri.py``). What it adds to cflib
(docs/crazyflie.md):

- its own connect timeout: cflib's ``open_link`` can wait forever (its UDP
  driver never resends), so the link is opened on a thread and the backend
  waits for "fully connected" or "connection failed" under a deadline (when
  the vehicle answered, the error says what was measured: ``link_timing``);
- the link's round trip (``round_trip_s``): at connect, for preflight; in
  flight, for the landing's prediction and the dead-man envelope;
- the firmware's version, device type and safety features (``firmware.py``);
- one log block (``stateEstimate.z``, ``stateEstimate.vz``, ``pm.vbat`` at
  10 ms; ``acc.z`` and ``supervisor.info`` where offered: ``log_block.py``),
  each sample stamped on the loop's clock when it arrives, or, delivered late
  (queued while the host was stopped), when the vehicle sent it (``SampleClock``);
- what the vehicle's own failsafe did (``own_failsafe``, from its supervisor's
  state: ``own_failsafe.py``);
- its own watchdog on the age of the newest sample: cflib notices a dead
  link only through socket errors and never notices a mute one;
- whether the vehicle still hears us when the telemetry stops (``uplink_age_s``,
  ``uplink.py``); ``link_alive`` while either that or the telemetry is fresh:
  a gap in the telemetry alone is the safety machine's to hold (docs/safety.md);
- thrust in newtons turned into the firmware's command units through the
  vehicle's calibration (``newtons_per_cmd``), with the firmware's 60000 clip
  applied here and the unlock setpoint (thrust 0) sent by the safety machine's
  ARMED phase;
- the firmware's emergency-stop keepalive, fed from the loop's own thread once
  armed, so a host that stops deciding (a killed process, a hung loop) cuts
  the motors within 1 s instead of leaving the last thrust on for 2 s;
- the emergency stop, and notify-setpoint-stop at the end; ``safe_stop`` and
  ``close`` may be called any number of times, from any path;
- link errors handled off the sending thread. cflib reports a failed send
  (a dead peer: "connection refused") by calling its link-error handler from
  inside ``Crazyflie.send_packet`` while it holds the send lock; the handler
  joins the ping thread, which waits for that lock: the caller (our loop)
  deadlocks forever. The backend hands every link error to a thread of its
  own, once, and no send of the loop's can raise into the loop.
"""

from __future__ import annotations

import math
import threading
import time
from typing import Any

from cfdeploy.runtime.backend import Backend
from cfdeploy.runtime.errors import BadInput
from cfdeploy.runtime.telemetry import SampledLink, Telemetry
from cfdeploy.vehicles.crazyflie.cflib_quirks import CflibWarnings, deferred_link_errors, init_drivers_once, quiet_cflib
from cfdeploy.vehicles.crazyflie.firmware import firmware_features, read_firmware_info
from cfdeploy.vehicles.crazyflie.link_timing import connect_timeout_message, echo_probe, measure_round_trip, ping_round_trip_s
from cfdeploy.vehicles.crazyflie.log_block import LOG_VARIABLES, SampleCount, log_config, offered_log_variables
from cfdeploy.vehicles.crazyflie.own_failsafe import SUPERVISOR_INFO, OwnFailsafeWatch, is_locked
from cfdeploy.vehicles.crazyflie.uplink import UplinkWatch
from cfdeploy.vehicles.crazyflie.uri import check_uri

MAX_CMD = 60000  # the firmware clips the legacy thrust here
KEEPALIVE_PERIOD_S = 0.1  # the firmware cuts after 1 s without one: ten chances, so a lossy link does not trip it

class CrazyflieBackend(SampledLink, Backend):
    """A Crazyflie through cflib. ``apply(thrust_n, now)`` takes TOTAL thrust in newtons.

    Parameters
    ----------
    uri : radio://... or udp://... (checked before anything is opened).
    newtons_per_cmd : the vehicle calibration's slope (N per thrust command unit).
    clock : the loop's clock (``now()`` in seconds); samples are stamped on it.
    connect_timeout_s : give up connecting after this long.
    log_period_ms : the log block's period (10 ms: the firmware's fastest).
    watchdog_s : ``link_alive`` turns False when the newest sample is older than this.
    keepalive : feed the firmware's emergency-stop watchdog once armed.
    max_round_trip_s : the slowest round trip a flight accepts (preflight's; the connect error names it).
    """

    name = "crazyflie"
    paced_by_telemetry = True

    def __init__(
        self,
        uri: str,
        newtons_per_cmd: float,
        clock: Any,
        *,
        connect_timeout_s: float = 5.0,
        log_period_ms: int = 10,
        watchdog_s: float = 0.1,
        keepalive: bool = True,
        max_round_trip_s: float | None = None,
    ) -> None:
        self.uri = check_uri(uri)
        if not (newtons_per_cmd > 0 and math.isfinite(newtons_per_cmd)):
            raise BadInput(f"the calibration's newtons per command unit must be > 0, not {newtons_per_cmd!r}")
        if not (connect_timeout_s > 0 and math.isfinite(connect_timeout_s)):
            raise BadInput(f"--connect-timeout must be a number of seconds > 0, not {connect_timeout_s!r}")
        if log_period_ms % 10 or not 10 <= log_period_ms <= 2540:
            raise BadInput(f"the Crazyflie logs in steps of 10 ms (10 to 2540 ms), not every {log_period_ms} ms")
        self.newtons_per_cmd = float(newtons_per_cmd)
        self.clock = clock
        self.connect_timeout_s = float(connect_timeout_s)
        self.log_period_ms = int(log_period_ms)
        self._log_variables: tuple[str, ...] = LOG_VARIABLES
        self.watchdog_s = float(watchdog_s)
        self.keepalive = keepalive
        self.max_round_trip_s = max_round_trip_s
        self._round_trip_s: float | None = None
        self.cf = None
        self.protocol_version: int | None = None
        self.firmware: dict[str, str] = {}
        self._version_answered = False
        self._cond = threading.Condition()
        self._sample: Telemetry | None = None  # the newest, as it arrived (``read`` adds the link's state)
        self._supervisor_info: int | None = None  # the newest sample's supervisor state bits (None: not logged)
        self._count = SampleCount()  # the samples by the vehicle's clock: when each was sent, how many came
        self._own = OwnFailsafeWatch()
        self._lost_reason: str | None = None
        self._latency_ms: list[float] = []
        self._log_config = None
        self._opened = False
        self._armed = False
        self._keepalive_t: float | None = None
        self._stopped = False
        self._estopped = False
        self._closed = False
        self.last_cmd = 0
        self.setpoints_sent = 0
        self._uplink = UplinkWatch(clock)
        self.library_warnings = CflibWarnings(clock.now)  # installed from open() to close()

    # -- connecting ----------------------------------------------------------------------
    def open(self) -> None:
        init_drivers_once()
        quiet_cflib()
        self.library_warnings.__enter__()
        from cflib.crazyflie import Crazyflie
        from cflib.crtp.crtpstack import CRTPPort

        cf = Crazyflie(rw_cache=None)
        cf._link_error_cb = deferred_link_errors(cf._link_error_cb)  # before open_link hands it to the driver
        self.cf = cf
        fully, failed = threading.Event(), threading.Event()
        why: list[str] = []

        def on_failed(uri: str, message: str) -> None:
            why.append(str(message))
            failed.set()

        answers: list[float] = []  # when each packet came in while connecting (monotonic s)

        def on_packet(pk: Any) -> None:
            answers.append(time.monotonic())

        cf.fully_connected.add_callback(lambda uri: fully.set())
        cf.connection_failed.add_callback(on_failed)
        cf.connection_lost.add_callback(self._on_lost)
        cf.disconnected_link_error.add_callback(self._on_lost)
        cf.link_statistics.latency_updated.add_callback(self._on_latency)
        cf.packet_received.add_callback(on_packet)
        opener = threading.Thread(target=cf.open_link, args=(self.uri,), name="cflib-open-link", daemon=True)
        opened_at = time.monotonic()
        opener.start()
        deadline = opened_at + self.connect_timeout_s
        while not (fully.is_set() or failed.is_set()) and time.monotonic() < deadline:
            fully.wait(0.01)
        cf.packet_received.remove_callback(on_packet)
        if not fully.is_set():
            self._close_in_background()
            if failed.is_set():
                first = next((line.strip() for line in why[0].splitlines() if line.strip()), "no reason given") if why else ""
                raise BadInput(f"no vehicle answered at {self.uri}: {first}")
            if answers:
                raise BadInput(connect_timeout_message(self.uri, answers, opened_at, time.monotonic(), self.connect_timeout_s,
                                                       self.max_round_trip_s))
            raise BadInput(f"no vehicle answered at {self.uri} within {self.connect_timeout_s:g} s")
        self._opened = True
        self.protocol_version = int(cf.platform.get_protocol_version())
        self._version_answered = read_firmware_info(cf, self.protocol_version, self.firmware)
        self._round_trip_s = measure_round_trip(cf, deadline)
        self.cf.add_header_callback(self._on_ping, CRTPPort.LINKCTRL, 0)  # from now on, the round trip as it is
        self._uplink.attach(self.cf)  # from now on, when anything last came from the vehicle
        self._start_log(deadline)

    def round_trip_s(self) -> float | None:
        """The link's round trip: at connect, the median of a few echo packets (preflight's); in flight, the newest
        answer to cflib's own pings (every 0.1 s), which the landing's prediction and the envelope count."""
        return self._round_trip_s

    def _start_log(self, deadline: float) -> None:
        self._log_variables = offered_log_variables(self.cf)
        config = log_config(self.log_period_ms, self._log_variables)
        try:
            self.cf.log.add_config(config)
        except (KeyError, AttributeError) as exc:
            self.close()
            raise BadInput(f"{self.uri}: the vehicle cannot log {', '.join(LOG_VARIABLES)} ({exc})") from None
        config.data_received_cb.add_callback(self._on_sample)
        self._log_config = config
        config.start()
        # The first sample within the rest of the connect budget (at least half a second).
        if not self.wait_for_sample(-1, self.clock.now() + max(deadline - time.monotonic(), 0.5)):
            self.close()
            raise BadInput(f"{self.uri} connected but sent no telemetry within {self.connect_timeout_s:g} s")

    # -- callbacks (cflib's threads) -------------------------------------------------------
    def _on_sample(self, timestamp: int, data: dict[str, float], config: Any) -> None:
        now = self.clock.now()
        with self._cond:
            previous = self._sample
            sent = self._count.sent_s(now, int(timestamp), None if previous is None else previous.vehicle_ms)
            info = data.get(SUPERVISOR_INFO)
            self._own.sample(sent, info)
            acc_z = data.get("acc.z")
            self._supervisor_info = None if info is None else int(info)
            self._sample = Telemetry(
                sent, float(data["stateEstimate.z"]), float(data["stateEstimate.vz"]), float(data["pm.vbat"]),
                acc_z_g=None if acc_z is None else float(acc_z), seq=0 if previous is None else previous.seq + 1,
                vehicle_ms=int(timestamp), arrived_s=now,
            )
            self._cond.notify_all()

    def _on_lost(self, uri: str, message: str) -> None:
        first = next((line.strip() for line in str(message).splitlines() if line.strip()), "link error")
        with self._cond:
            self._lost_reason = self._lost_reason or first
            self._cond.notify_all()

    def _on_latency(self, latency_ms: float) -> None:
        self._latency_ms.append(float(latency_ms))

    def _on_ping(self, pk: Any) -> None:
        round_trip = ping_round_trip_s(pk)
        if round_trip is not None:
            self._round_trip_s = round_trip

    def features(self) -> dict[str, Any]:
        """The safety features the firmware offers this flight, as connecting found them (docs/crazyflie.md)."""
        return firmware_features(self.protocol_version, self._log_variables, self.keepalive, self._version_answered)

    def locked(self) -> str | None:
        """Why the vehicle cannot fly until rebooted (its supervisor's state says locked), or None (or not logged)."""
        if self._sample is not None and is_locked(self._supervisor_info):
            return "its supervisor reports it locked (the firmware's emergency stop or keepalive watchdog): a reboot is required"
        return None

    @property
    def keepalive_fed(self) -> bool:
        return self._keepalive_t is not None

    @property
    def emergency_stopped(self) -> bool:
        return self._estopped

    # -- what the loop uses --------------------------------------------------------------
    def read(self, now: float) -> Telemetry | None:
        """The newest sample with the link's state at ``now``: alive (and else why not), the uplink's age, the round trip."""
        sample = self._sample
        if sample is None:
            return None
        alive = self.link_alive(now)
        return sample.with_link(alive, None if alive else self._lost_reason, self._uplink.age_s(now), self._round_trip_s)

    def uplink_age_s(self, now: float) -> float | None:
        """How long since anything came from the vehicle (an acknowledgement, any packet); None before connecting."""
        return self._uplink.age_s(now)

    def link_alive(self, now: float) -> bool:
        """False once the link is lost, or when neither a sample nor anything else came within ``watchdog_s``."""
        if self._lost_reason is not None:
            return False
        sample, heard = self._sample, self._uplink.age_s(now)
        return (sample is not None and now - sample.t_s <= self.watchdog_s) or (heard is not None and heard <= self.watchdog_s)

    def own_failsafe(self, timeout_s: float = 0.5) -> str | None:
        """What the vehicle's own failsafe did, in words (``own_failsafe``), once a fresh sample is in (within
        ``timeout_s``: the late ones drained), or None where it did nothing before the host's own emergency stop."""
        called_s = self.clock.now()
        with self._cond:
            while not (self._sample is not None and self._sample.arrived_s >= called_s
                       and self.clock.now() - self._sample.t_s <= self.watchdog_s):
                remaining = called_s + timeout_s - self.clock.now()
                if remaining <= 0 or self._lost_reason is not None:
                    break
                self._cond.wait(remaining)
            sample = self._sample
        return self._own.said(sample.z_m if sample is not None else None)

    def arm(self, now: float) -> None:
        """Start feeding the emergency-stop watchdog (where cflib has it)."""
        self._armed = True
        self._feed_keepalive(now, force=True)

    def thrust_cmd(self, thrust_n: float) -> int:
        """Total thrust (N) in the firmware's command units, within [0, 60000]."""
        if not math.isfinite(thrust_n) or thrust_n <= 0:
            return 0
        return int(min(round(thrust_n / self.newtons_per_cmd), MAX_CMD))

    def apply(self, u: float, now: float) -> None:
        """Send total thrust ``u`` (N) as one legacy setpoint (thrust 0 is the unlock setpoint)."""
        cmd = self.thrust_cmd(u)
        self.last_cmd = cmd
        if self._estopped or self.cf is None or self.cf.link is None:
            return
        try:
            self.cf.commander.send_setpoint(0.0, 0.0, 0.0, cmd)
            self.setpoints_sent += 1
            sample = self._sample
            if self._armed and self._uplink.probe_due(now, sample.t_s if sample is not None else None):
                self.cf.send_packet(echo_probe(now))  # no telemetry: does the vehicle still hear us?
                self._uplink.probes_sent += 1
            self._own.setpoint(now, self._sample.z_m if self._sample is not None else None)
            self._feed_keepalive(now)
        except Exception as exc:  # the link went away between the check and the send
            self._on_lost(self.uri, f"send failed: {exc}")

    def _feed_keepalive(self, now: float, force: bool = False) -> None:
        if not (self.keepalive and self._armed) or self._estopped or self.cf is None or self.cf.link is None:
            return
        if force or self._keepalive_t is None or now - self._keepalive_t >= KEEPALIVE_PERIOD_S:
            supervisor = getattr(self.cf, "supervisor", None)
            if supervisor is not None and hasattr(supervisor, "send_emergency_stop_watchdog"):
                try:
                    supervisor.send_emergency_stop_watchdog()
                except Exception as exc:
                    self._on_lost(self.uri, f"send failed: {exc}")
                self._keepalive_t = now

    def disarm(self, now: float) -> None:
        """Nothing to send: the motors are off, and ``safe_stop``'s notify-setpoint-stop ends the stream."""

    def emergency_stop(self) -> None:
        """Motors off and locked, now (best effort: the link may be gone); the keepalive stops."""
        if self._estopped:
            return
        self._estopped = True
        self._own.host_stop(self.clock.now())
        cf = self.cf
        if cf is None or cf.link is None:
            return
        try:
            cf.supervisor.send_emergency_stop()
            cf.commander.send_setpoint(0.0, 0.0, 0.0, 0)
        except Exception:  # the link died under us: nothing more can be sent
            pass

    # -- leaving ---------------------------------------------------------------------------
    def safe_stop(self) -> None:
        """Thrust 0, then notify-setpoint-stop (the firmware's end of a setpoint stream). Idempotent."""
        if self._stopped:
            return
        self._stopped = True
        cf = self.cf
        if cf is None or cf.link is None:
            return
        try:
            if not self._estopped:
                cf.commander.send_setpoint(0.0, 0.0, 0.0, 0)
            cf.commander.send_notify_setpoint_stop()
        except Exception:
            pass

    def close(self, timeout_s: float = 1.5) -> None:
        """Stop logging and close the link; never blocks longer than ``timeout_s``. Idempotent."""
        if self._closed:
            return
        self._closed = True
        self.library_warnings.__exit__()
        cf = self.cf
        if cf is None:
            return
        if self._log_config is not None and cf.link is not None:
            try:
                self._log_config.stop()
            except Exception:
                pass
        closer = self._close_in_background()
        closer.join(timeout_s)

    def _close_in_background(self) -> threading.Thread:
        cf = self.cf

        def close() -> None:
            try:
                cf.close_link()
            except Exception:
                pass

        closer = threading.Thread(target=close, name="cflib-close-link", daemon=True)
        closer.start()
        return closer

    # -- figures ---------------------------------------------------------------------------
    def not_restored(self) -> list[str]:
        """Nothing: a Crazyflie flight changes no setting on the vehicle."""
        return []

    def link_figures(self) -> dict[str, Any]:
        """Telemetry packets received and lost (from the gaps in the vehicle's timestamps), round trip."""
        with self._cond:
            counted = self._count.figures(self.log_period_ms)
        latency = self._latency_ms
        return {
            **counted,
            "round_trip_ms": (float(sorted(latency)[len(latency) // 2]) if latency else None),
            "round_trip_note": "cflib's link statistics (a 95th percentile of its echo pings, every 0.1 s), median over the flight",
            "setpoints_sent": self.setpoints_sent,
            "uplink_probes_sent": self._uplink.probes_sent,
            "link_lost_reason": self._lost_reason,
        }

    def describe(self) -> dict[str, Any]:
        from importlib.metadata import PackageNotFoundError, version

        try:
            cflib_version = version("cflib")
        except PackageNotFoundError:
            cflib_version = "unknown"
        return {
            "name": self.name,
            "uri": self.uri,
            "cflib": cflib_version,
            "protocol_version": self.protocol_version,
            "firmware_version": self.firmware.get("firmware_version", "unknown"),
            "device_type": self.firmware.get("device_type", "unknown"),
            "features": self.features(),
            "log_block": {"variables": list(self._log_variables), "period_ms": self.log_period_ms},
            "newtons_per_cmd": self.newtons_per_cmd,
            "max_cmd": MAX_CMD,
            "watchdog_s": self.watchdog_s,
            "emergency_stop_keepalive": self.keepalive,
            "round_trip_ms_at_connect": self._round_trip_s * 1e3 if self._round_trip_s is not None else None,
        }

