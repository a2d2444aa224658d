"""What the console shows, as rich Text made from a `LinkSnapshot`. Pure: no textual, no bus."""

from __future__ import annotations

import math

from rich.text import Text

from deploy.console.link import LinkSnapshot
from deploy.console.twist import Twist

MODE_STYLES = {"damp": "bold white on red", "walk": "bold black on green", "stand": "bold black on yellow",
               "idle": "bold white on grey37"}
KEYS_HELP = ("space E-STOP (any time) | r reset | s stand | w walk | a arm/disarm attack | "
             "up/down vx | left/right yaw | z/c vy | x zero | o take over | q quit")


def connection_line(snap: LinkSnapshot, robot_id: str, status_key: str) -> Text:
    line = Text(f"robot {robot_id}   ", style="bold")
    if snap.status_age_s is None:
        line.append(f"waiting for the daemon on {status_key}", style="bold yellow")
    elif snap.stale:
        line.append(f"no status for {snap.status_age_s:.1f} s", style="bold white on red")
    else:
        line.append(f"connected (status {snap.status_age_s * 1000:.0f} ms ago)", style="green")
    line.append(f"   heartbeat #{snap.heartbeat_seq}", style="dim")
    return line


def mode_text(snap: LinkSnapshot) -> tuple[str, str]:
    """The big mode label and the mode's name (for its colour); '?' before the first Status."""
    if snap.status is None:
        return "?", "unknown"
    mode = snap.status.mode
    return mode.upper() + ("  (stale)" if snap.stale else ""), mode


def operator_line(snap: LinkSnapshot, console_id: str) -> Text:
    status = snap.status
    line = Text("operator: ", style="bold")
    if snap.role == "waiting" or status is None:
        line.append("unknown")
    elif snap.role == "operator":
        line.append("you", style="bold green").append(f" ({console_id})")
    elif snap.role == "watcher":
        line.append(status.operator).append("   watching: only e-stop; o takes over", style="bold yellow")
    elif snap.role == "claiming":
        line.append("none   claiming...", style="yellow")
    else:
        line.append("none   o to claim", style="yellow")
    return line


def trip_line(snap: LinkSnapshot) -> Text:
    line = Text("trip: ", style="bold")
    rule = snap.status.trip_rule if snap.status is not None else ""
    if not rule:
        return line.append("none", style="dim")
    line.append(rule, style="bold red")
    ev = snap.trip_event
    if ev is not None and ev.rule == rule:
        line.append(f"   value {ev.value:.4g} (threshold {ev.threshold:.4g})")
        if ev.detail:
            line.append(f"   {ev.detail}")
    return line


def _onoff(flag: bool, on: str, off: str, bad_when: bool) -> Text:
    return Text(on if flag else off, style="bold red" if flag == bad_when else "green")


def health_lines(snap: LinkSnapshot) -> Text:
    s = snap.status
    if s is None:
        return Text("no Status yet", style="dim")
    out = Text()
    out.append(f"loop {s.loop_rate_hz:6.1f} Hz   jitter {s.period_error_ms:6.2f} ms   compute {s.compute_ms:6.2f} ms"
               f"   missed deadlines {s.missed_deadlines}\n")
    out.append(f"tilt {math.degrees(s.tilt_rad):5.1f} deg   estimator ")
    out.append_text(_onoff(s.estimator_healthy, "healthy", "UNHEALTHY", bad_when=False))
    out.append("   watchdog ").append_text(_onoff(s.watchdog, "on", "OFF", bad_when=False))
    out.append("   attack ").append_text(_onoff(s.attack_armed, "ARMED", "disarmed", bad_when=True))
    return out


def _fmt(t: Twist) -> str:
    return f"vx {t.vx:+.2f} m/s  vy {t.vy:+.2f} m/s  wz {t.wz:+.2f} rad/s"


def twist_lines(snap: LinkSnapshot, twist_enabled: bool) -> Text:
    out = Text()
    out.append("target ", style="bold").append(_fmt(snap.target) + "\n")
    out.append("sent   ", style="bold").append(_fmt(snap.sent))
    if not twist_enabled:
        out.append("\ntwist disabled: no policy in the run config (command ranges 0)", style="yellow")
    if snap.deadman_held is not None:
        out.append("\ndead-man ").append("held" if snap.deadman_held else "released",
                                         style="green" if snap.deadman_held else "yellow")
    if snap.pad_note:
        out.append(f"   {snap.pad_note}", style="bold red" if "lost" in snap.pad_note else "")
    return out


def events_text(snap: LinkSnapshot) -> Text:
    out = Text("events (daemon time, kind, rule, detail)\n", style="bold")
    if not snap.events:
        return out.append("none yet", style="dim")
    for ev in reversed(snap.events):  # newest first: the one that matters is at the top
        style = "red" if ev.kind in ("trip", "fault", "fall") else ""
        out.append(f"{ev.t:10.2f}  {ev.kind:<8} {ev.rule:<14} {ev.detail}\n", style=style)
    out.rstrip()
    return out
