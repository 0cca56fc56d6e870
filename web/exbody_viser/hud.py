"""What the HUD says, as plain functions of a bus :class:`~.bus.Snapshot` (no viser here).

Each row has a stable element id (``exbody-hud-<key>``) so tests and scripts can read the
values from the page's DOM.
"""

from __future__ import annotations

import html
from dataclasses import dataclass

from .bus import STATE_TIMEOUT_S, Snapshot
from .msgs import M


# What each label means, shown on hover.
_TITLES = {
    "error": "mean and max over the 23 joints of |reference - twin|",
    "loop": "server ticks per second measured from the states' tick numbers; states received per second",
    "rejected": "payloads the server refused (TwinState.rejected_msgs)",
    "refused": "payloads on the state / session keys this viewer refused",
    "sender": "the sender id of this page's Control messages",
    "rec": "clip recording (start/stop_recording); the session's full recording always runs",
    "replay": "the replay's position (tick of the state shown), speed and play/pause",
}


def is_replay(snap: Snapshot) -> bool:
    """The server is a replay (``exbody replay --publish``), not a live session."""
    return snap.info is not None and snap.info.replay is not None


def recording_status(snap: Snapshot) -> tuple[str, str]:
    """Live sessions: whether a clip is recording, and the last clip written."""
    info = snap.info
    if info is None:
        return "-", "idle"
    hz = info.control_hz or 50.0
    last = f"last clip {info.clips[-1].replace(chr(92), '/').rsplit('/', 1)[-1]}" if info.clips else ""
    if info.clip_from_tick is not None:
        text = f"REC since tick {info.clip_from_tick} ({info.clip_from_tick / hz:.1f} s)"
        return text + (f"; {last}" if last else ""), "bad"
    return (f"off; {last} ({len(info.clips)} written)" if last else "off"), "ok" if last else "idle"


def replay_status(snap: Snapshot) -> tuple[str, str]:
    """Replays: the tick shown (from the newest state), of how many, the speed, play/pause."""
    info = snap.info
    r = info.replay if info is not None else None
    if r is None:
        return "-", "idle"
    hz = info.control_hz or 50.0
    tick = snap.state.tick if snap.state is not None else r.tick
    last = max(r.total_ticks - 1, 0)
    mode = "paused" if r.paused else "playing"
    if r.seeking_to is not None:
        return (f"tick {tick} of {r.first_tick}-{last}, seeking to tick {r.seeking_to} "
                f"({r.seeking_to / hz:.2f} s)..."), "warn"
    return (f"tick {tick} of {r.first_tick}-{last} ({tick / hz:.2f} s / {last / hz:.2f} s), "
            f"{r.speed:g}x, {mode}"), "warn" if r.paused else "ok"


@dataclass(frozen=True)
class Row:
    key: str
    label: str
    value: str
    level: str = "ok"  # ok | warn | bad | idle


def tracking_error(state) -> tuple[float, float, str]:
    """Mean and max of |ref - actual| over the joints (rad), and the worst joint's name."""
    ref, act = state.ref_joint_pos_rad, state.joint_pos_rad
    n = min(len(ref), len(act))
    if n == 0:
        return 0.0, 0.0, "-"
    errs = [abs(r - a) for r, a in zip(ref[:n], act[:n])]
    worst = max(range(n), key=errs.__getitem__)
    names = M.EXBODY2_JOINTS
    name = names[worst] if worst < len(names) else str(worst)
    return sum(errs) / n, errs[worst], name.removesuffix("_joint")


#: A source whose last health report is older than this (s) is shown as silent.
HEALTH_STALE_S = 3.0


def source_health(info, source: str) -> tuple[str, str]:
    """The active source's own report (``SessionInfo.source_health``): state, fps, latency,
    drops; "no reports" for sources that send none (files, the built-in program)."""
    seen = [h for h in (getattr(info, "source_health", None) or []) if h.health.source == source]
    if not seen:
        return "no reports", "idle"
    h, age = seen[0].health, seen[0].age_secs
    text = f"{h.state}, {h.fps:.0f} fps"
    if h.latency_ms is not None:
        text += f", {h.latency_ms:.0f} ms"
    if h.drops:
        text += f", {h.drops} dropped"
    if h.detail:
        text += f": {h.detail}"
    if age > HEALTH_STALE_S:
        return f"{text} (no report for {age:.0f} s)", "bad"
    return text, "ok" if h.state == "running" else "warn"


def connection_status(snap: Snapshot) -> tuple[str, str]:
    if snap.state is None:
        return "waiting for server", "idle"
    if snap.state_age_s is not None and snap.state_age_s >= STATE_TIMEOUT_S:
        return f"server lost {snap.state_age_s:.0f} s ago: waiting for server", "bad"
    return "connected", "ok"


def rows(snap: Snapshot, sender: str | None = None) -> list[Row]:
    status, level = connection_status(snap)
    out = [Row("server", "Server", status, level)]
    info, st = snap.info, snap.state
    out.append(Row("session", "Session", info.session_id if info else "-", "ok" if info else "idle"))
    if st is None:
        for key, label in (("source", "Source"), ("source_health", "Source health"), ("policy", "Policy"), ("reference", "Reference"),
                           ("label", "Action"), ("recognised", "Recognised"), ("selection", "Selection"),
                           ("run", "State"),
                           ("error", "Tracking error"), ("worst", "Worst joint"), ("loop", "Loop"),
                           ("rejected", "Rejected")):
            out.append(Row(key, label, "-", "idle"))
    else:
        live = level == "ok"
        out.append(Row("source", "Source", st.source))
        out.append(Row("source_health", "Source health", *source_health(info, st.source)))
        blend = getattr(st, "switch_blend", None)
        if blend is None:
            out.append(Row("policy", "Policy", st.controller))
        else:
            out.append(Row("policy", "Policy", f"{st.controller} (switching: blend {100 * blend:.0f}%)", "warn"))
        mode = st.reference_mode
        mode_level = "idle" if mode is None else ("ok" if mode == "tracking" else "warn")
        out.append(Row("reference", "Reference", mode or "as sent", mode_level))
        out.append(Row("label", "Action", st.label or "-", "ok" if st.label else "idle"))
        # The action recogniser (serve --registry with a recogniser): its label and probability.
        rl, rp = getattr(st, "recognised_label", None), getattr(st, "recognised_confidence", None)
        out.append(Row("recognised", "Recognised", f"{rl} (p {rp:.2f})" if rl is not None and rp is not None else "-",
                       "ok" if rl is not None else "idle"))
        # Automatic selection by label (serve --registry): its last decision and the reason.
        selection = getattr(info, "selection", None) if info else None
        out.append(Row("selection", "Selection", selection or "manual (no registry)", "ok" if selection else "idle"))
        if st.fallen:
            run, run_level = "FALLEN", "bad"
        elif st.paused:
            run, run_level = "paused", "warn"
        else:
            run, run_level = "running", "ok"
        out.append(Row("run", "State", run, run_level if live else "idle"))
        mean, worst, joint = tracking_error(st)
        out.append(Row("error", "Tracking error", f"{mean:.3f} rad mean, {worst:.3f} max",
                       "warn" if mean > 0.1 else "ok"))
        out.append(Row("worst", "Worst joint", joint, "idle"))
        if snap.tick_rate_hz is not None and live:
            hz = snap.tick_rate_hz
            expected = info.control_hz if info else 50.0
            loop = f"{hz:.1f} Hz, {snap.recv_rate_hz:.0f}/s received, tick {st.tick}"
            loop_level = "ok" if abs(hz - expected) <= 0.1 * expected else "warn"
        else:
            loop, loop_level = f"tick {st.tick}", "idle" if not live else "ok"
        out.append(Row("loop", "Loop", loop, loop_level))
        out.append(Row("rejected", "Rejected", str(st.rejected_msgs), "warn" if st.rejected_msgs else "ok"))
    if is_replay(snap):
        out.append(Row("replay", "Replay", *replay_status(snap)))
    else:
        out.append(Row("rec", "Recording", *recording_status(snap)))
    refused = snap.refused_total
    err = snap.last_error
    out.append(Row("refused", "Refused here", f"{refused}" + (f" (last: {err})" if err and refused else ""),
                   "warn" if refused else "ok"))
    if sender:
        out.append(Row("sender", "This viewer", sender, "idle"))
    return out


_COLOURS = {"ok": "inherit", "warn": "#c77700", "bad": "#d0312d", "idle": "#888888"}


def to_html(rows_: list[Row]) -> str:
    """One line per row whatever the values (long ones are cut with an ellipsis and shown
    whole on hover), so the controls below the HUD never move under the pointer."""
    cells = []
    for r in rows_:
        colour = _COLOURS.get(r.level, "inherit")
        value = html.escape(r.value)
        cells.append(
            f'<tr><td title="{html.escape(_TITLES.get(r.key, r.label))}" style="width:34%;padding:1px 6px 1px 0;'
            f'color:#888;white-space:nowrap;overflow:hidden;text-overflow:ellipsis">{html.escape(r.label)}</td>'
            f'<td id="exbody-hud-{r.key}" data-level="{r.level}" title="{value}" '
            f'style="padding:1px 0;color:{colour};white-space:nowrap;overflow:hidden;text-overflow:ellipsis">'
            f"{value}</td></tr>"
        )
    return ('<table id="exbody-hud" style="font-size:0.8em;border-collapse:collapse;width:100%;'
            'table-layout:fixed">' + "".join(cells) + "</table>")
