"""A recording as one static figure (``telecath replay FILE --plot OUT.png``; matplotlib, the ``plot`` extra).

Rows, against the recorder's receive time (s from the first message): the three joints,
commanded versus measured (``state`` stream); the forces the follower sensed (``feedback``,
T in N on the left axis, R and B in mN·m on the right) and the force the master reports
rendering (its status, ``felt``); the round-trip time of both sites (status p50 and p95, ms)
with the command stream's loss; and the follower's mode as steps, with each site's mode
transitions marked.
"""

from __future__ import annotations

from pathlib import Path

import msgspec

from telecath.core.errors import UserError
from telecath.core.messages import STREAM_TYPES, decoder_for
from telecath.core.status import MasterStatus, decode_status
from telecath.observe.recording import KIND_SAMPLE, KIND_STATUS, read_recording

FORCE_EVERY = 10  # feedback samples kept per plotted point (1 kHz -> 100 Hz)
MODES = ("IDLE", "CLUTCH", "ENGAGED", "HOLD", "FAULT")
JOINTS = (("T_mm", "T (mm)"), ("R_deg", "R (deg)"), ("B_deg", "B (deg)"))


class _Series(msgspec.Struct):
    t: list[float] = []
    values: list = []

    def add(self, t: float, value) -> None:
        self.t.append(t)
        self.values.append(value)


def read_series(path) -> dict[str, _Series]:
    """The plotted series of a recording (times in s from its first message)."""
    series: dict[str, _Series] = {name: _Series() for name in (
        "commanded", "measured", "force", "felt", "rtt_follower", "rtt_master", "command_loss", "mode", "events")}
    t0 = None
    feedbacks = 0
    for message in read_recording(path):
        t0 = message.log_time_ns if t0 is None else t0
        t = (message.log_time_ns - t0) / 1e9
        if message.kind == KIND_SAMPLE and message.stream in STREAM_TYPES and message.message_encoding == "msgpack":
            stream = message.stream
            if stream not in ("state", "feedback", "event"):
                continue
            if stream == "feedback":
                feedbacks += 1
                if feedbacks % FORCE_EVERY:
                    continue
            try:
                decoded = decoder_for(stream).decode(message.data)
            except (msgspec.DecodeError, msgspec.ValidationError):
                continue
            if stream == "state":
                series["commanded"].add(t, decoded.commanded)
                series["measured"].add(t, decoded.measured)
                series["mode"].add(t, str(decoded.mode.value))
            elif stream == "feedback":
                series["force"].add(t, decoded.force)
            else:
                series["events"].add(t, (decoded.site, decoded.to_mode))
        elif message.kind == KIND_STATUS:
            try:
                status = decode_status(message.data)
            except (msgspec.DecodeError, msgspec.ValidationError):
                continue
            site = "master" if isinstance(status, MasterStatus) else "follower"
            series[f"rtt_{site}"].add(t, (status.rtt_ms.p50, status.rtt_ms.p95))
            if site == "master" and status.force is not None:
                series["felt"].add(t, status.force)
            command = status.link.get("master/command") if site == "follower" else None
            if command is not None:
                series["command_loss"].add(t, command.loss)
    return series


def _matplotlib():
    try:
        import matplotlib  # optional extra: plot

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt  # optional extra: plot
    except ImportError:
        raise UserError("--plot: needs matplotlib: pip install 'telecath[plot]'") from None
    return plt


def plot_recording(path, out_png) -> dict:
    """Draw the figure of ``path`` into ``out_png``; returns ``{"path", "panels", "points"}``."""
    out = Path(out_png)
    if out.suffix.lower() != ".png":
        raise UserError(f"--plot: expected an OUT.png path, got {str(out_png)!r}")
    if not out.parent.is_dir():
        raise UserError(f"--plot: directory {out.parent} does not exist")
    plt = _matplotlib()
    series = read_series(path)
    if not series["measured"].t and not series["force"].t:
        raise UserError(f"{path}: no follower state or feedback to plot (is it a telecath recording of a session?)")
    fig, axes = plt.subplots(6, 1, figsize=(11, 14), sharex=True)
    panels = []
    for ax, (field, label) in zip(axes[:3], JOINTS):
        for name, style in (("commanded", "--"), ("measured", "-")):
            s = series[name]
            ax.plot(s.t, [getattr(q, field) for q in s.values], style, label=name)
        ax.set_ylabel(label)
        ax.legend(loc="upper right")
        panels.append(f"joint {field}")
    _forces(axes[3], series)
    _rtt(axes[4], series)
    _modes(axes[5], series)
    panels += ["forces", "rtt and loss", "modes"]
    axes[-1].set_xlabel("time (s, recorder receive time from the first message)")
    fig.suptitle(f"{Path(path).name}")
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return {"path": str(out), "panels": panels, "points": {k: len(s.t) for k, s in series.items()}}


def _forces(ax, series: dict[str, _Series]) -> None:
    sensed, felt = series["force"], series["felt"]
    ax.plot(sensed.t, [f.T_n for f in sensed.values], label="T sensed (N)")
    if felt.t:
        ax.plot(felt.t, [f.T_n for f in felt.values], "o", markersize=3, label="T felt (N, master status)")
    ax.set_ylabel("force T (N)")
    right = ax.twinx()
    right.plot(sensed.t, [f.R_mnm for f in sensed.values], color="tab:green", label="R sensed (mN·m)")
    right.plot(sensed.t, [f.B_mnm for f in sensed.values], color="tab:red", label="B sensed (mN·m)")
    right.set_ylabel("R, B (mN·m)")
    ax.legend(loc="upper left")
    right.legend(loc="upper right")


def _rtt(ax, series: dict[str, _Series]) -> None:
    for site in ("master", "follower"):
        s = series[f"rtt_{site}"]
        ax.plot(s.t, [v[0] for v in s.values], label=f"{site} RTT p50")
        ax.plot(s.t, [v[1] for v in s.values], ":", label=f"{site} RTT p95")
    ax.set_ylabel("RTT (ms)")
    ax.legend(loc="upper left")
    loss = series["command_loss"]
    if loss.t:
        right = ax.twinx()
        right.plot(loss.t, [100 * v for v in loss.values], color="black", alpha=0.5, label="command loss (%)")
        right.set_ylabel("loss (%)")
        right.legend(loc="upper right")


def _modes(ax, series: dict[str, _Series]) -> None:
    modes = series["mode"]
    levels = {m: i for i, m in enumerate(MODES)}
    ax.step(modes.t, [levels.get(m, -1) for m in modes.values], where="post", label="follower mode")
    for t, (site, to_mode) in zip(series["events"].t, series["events"].values):
        ax.axvline(t, color="tab:orange" if site == "master" else "tab:gray", alpha=0.4, linewidth=0.8)
        ax.annotate(f"{site[0]}:{to_mode}", (t, len(MODES) - 0.5), fontsize=6, rotation=90, va="top")
    ax.set_yticks(range(len(MODES)), MODES)
    ax.set_ylim(-1.5, len(MODES))
    ax.set_ylabel("mode")


__all__ = ["plot_recording", "read_series"]
