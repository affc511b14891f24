"""How fast a Crazyflie link is, judged on the host: late samples, a connect that timed out, the vehicle's own cut."""

from __future__ import annotations

from cfdeploy.vehicles.crazyflie.link_timing import LATE_S, SampleClock, connect_timeout_message
from cfdeploy.vehicles.crazyflie.own_failsafe import OwnFailsafeWatch, is_locked


def test_a_sample_on_time_keeps_its_arrival_and_a_queued_one_gets_the_vehicles_clock():
    clock = SampleClock()
    # 100 Hz, 3 ms on the way: each sample is dated by its arrival.
    for k in range(100):
        assert clock.sent_s(10.003 + 0.01 * k, 0.01 * k) == 10.003 + 0.01 * k
    # The host was stopped for 3 s: 300 samples come at once when it is back, all at the same arrival.
    burst = [clock.sent_s(14.0, 1.0 + 0.01 * k) for k in range(300)]
    assert burst[0] < 11.1 and burst[-1] > 13.9  # when the vehicle sent them, on the host's clock
    assert all(b >= a for a, b in zip(burst, burst[1:])) and clock.late >= 290  # the last few: on time again
    # Jitter within LATE_S is not lateness; a minute of the two clocks drifting 50 ppm apart is not either.
    assert clock.sent_s(14.0 + 0.5 * LATE_S, 4.0) == 14.0 + 0.5 * LATE_S
    late_before = clock.late
    for k in range(6000):
        clock.sent_s(14.01 + 0.01 * k * (1 + 50e-6), 4.01 + 0.01 * k)
    assert clock.late == late_before


def test_a_connect_that_timed_out_says_what_it_measured():
    slow = [0.301 * (k + 1) for k in range(9)]  # a request-reply pair every 301 ms
    said = connect_timeout_message("udp://127.0.0.1:1", slow, 0.0, 3.0, 3.0, 0.03)
    assert "answered 9 packets" in said and "round trip 301 ms" in said and "too slow to fly" in said
    said = connect_timeout_message("udp://127.0.0.1:1", slow, 0.0, 3.0, 3.0, 0.5)
    assert "--connect-timeout 36" in said  # slow but flyable: give it longer
    lost = [0.001 * k + 0.001 for k in range(5)]  # five quick answers, then nothing: a packet lost
    said = connect_timeout_message("udp://127.0.0.1:1", lost, 0.0, 3.0, 3.0, 0.03)
    assert "answered 5 packets" in said and "then nothing for 3.0 s" in said and "lost" in said
    assert "answered 1 packet but" in connect_timeout_message("udp://127.0.0.1:1", [0.002], 0.0, 3.0, 3.0, 0.03)


def test_the_vehicles_own_cut_is_told_from_the_hosts_emergency_stop():
    locked, unlocked = 1 << 6 | 1 << 2, 1 << 0 | 1 << 1 | 1 << 2 | 1 << 3 | 1 << 4
    assert is_locked(locked) and not is_locked(unlocked) and not is_locked(None)
    own = OwnFailsafeWatch()
    own.sample(5.0, unlocked)
    own.setpoint(5.0, 0.5)
    own.sample(6.0, locked)  # the keepalive's watchdog, a second after the host's last setpoint
    own.host_stop(9.0)  # the host's own emergency stop, once it is back
    said = own.said(0.0)
    assert said.startswith("the vehicle's own failsafe cut its motors and locked it 1.00 s after") and "fell from 0.50 m to 0.00 m" in said
    ours = OwnFailsafeWatch()
    ours.setpoint(5.0, 0.5)
    ours.host_stop(5.01)
    ours.sample(5.02, locked)  # locked by the host's own emergency stop: not the vehicle's doing
    assert ours.said(0.0) is None
