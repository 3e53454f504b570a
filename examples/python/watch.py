#!/usr/bin/env python3
"""Watch a running servo instance from Python, through iceoryx2's own bindings.

Subscribes (read-only) to ``servo/<instance>/camera/frames`` (Mono8 pixels with a
``FrameHeader``), ``servo/<instance>/vision/centres`` (``CentreSet``) and, where they
exist, ``vision/active`` and ``control/state``; prints one line a second, and at the end
(after ``--frames N`` frames, Ctrl-C, or the instance stopping) plots the latest frame
with the cups vision found in it, and vision's processing time and the first cup's x
position over the run.

    python3 watch.py [--instance line0] [--frames N] [--save PNG] [--timeout S]

The ctypes structures below mirror ``shm-schema/src/lib.rs`` byte for byte and carry the
same type names (``type_name()``): iceoryx2 compares name, size and alignment of the
payload and of the user header when a port opens a service, and refuses a mismatch
(``IncompatibleTypes``) instead of handing over garbage.

The watcher only opens services (the instance creates them), asks for none of their
settings, and polls; the services use safe overflow, so a slow watcher loses its own
oldest samples and never holds up the loop.
"""

import argparse
import collections
import ctypes
import os
import re
import signal
import sys
import time

try:
    import iceoryx2 as iox2
except ImportError:  # pragma: no cover - depends on the environment
    sys.exit(
        "watch.py: the iceoryx2 Python package is missing: "
        "pip install -r examples/python/requirements.txt"
    )
import numpy as np

# Schema version of shm-schema (SCHEMA_VERSION): the suffix of every type name.
SCHEMA = 2
DEFAULT_INSTANCE = "line0"
MAX_CUPS = 16

# CupCentre.state
MEASURED, FILLED, REJECTED = 0, 1, 2
ALGORITHMS = {0: "bbox", 1: "ruler", 2: "cog", 3: "edgefit"}
FRAME_MODES = {0: "roi", 1: "vga"}
CONTROL_MODES = {
    0: "idle", 1: "calibrate", 2: "home", 3: "servo", 4: "blind",
    5: "stopping", 6: "fault", 7: "done", 8: "recover",
}  # fmt: skip
# CentreSet.flags
BAD_FRAME = 8


class FrameHeader(ctypes.Structure):
    """User header of camera/frames; the payload is width * height bytes of Mono8."""

    _fields_ = [
        ("seq", ctypes.c_uint64),
        ("t_exposure_ns", ctypes.c_uint64),
        ("t_published_ns", ctypes.c_uint64),
        ("width", ctypes.c_uint32),
        ("height", ctypes.c_uint32),
        ("offset_x", ctypes.c_int32),
        ("offset_y", ctypes.c_int32),
        ("mode", ctypes.c_uint32),
        ("exposure_ns", ctypes.c_uint32),
    ]

    @staticmethod
    def type_name() -> str:
        return f"servo.FrameHeader.v{SCHEMA}"


class CupCentre(ctypes.Structure):
    """One cup of a CentreSet, in frame pixels (origin: centre of the top-left pixel)."""

    _fields_ = [
        ("x_px", ctypes.c_float),
        ("y_px", ctypes.c_float),
        ("residual_px", ctypes.c_float),
        ("state", ctypes.c_uint8),
        ("col", ctypes.c_uint8),
        ("row", ctypes.c_uint8),
        ("reason", ctypes.c_uint8),
    ]

    @staticmethod
    def type_name() -> str:
        return f"servo.CupCentre.v{SCHEMA}"


class CentreSet(ctypes.Structure):
    """The cups vision found in one frame (vision/centres)."""

    _fields_ = [
        ("seq", ctypes.c_uint64),
        ("t_exposure_ns", ctypes.c_uint64),
        ("t_frame_published_ns", ctypes.c_uint64),
        ("t_frame_received_ns", ctypes.c_uint64),
        ("t_published_ns", ctypes.c_uint64),
        ("processing_ns", ctypes.c_uint32),
        ("instance", ctypes.c_uint32),
        ("algorithm", ctypes.c_uint8),
        ("polarity", ctypes.c_uint8),
        ("count", ctypes.c_uint8),
        ("flags", ctypes.c_uint8),
        ("mode", ctypes.c_uint8),
        ("pad", ctypes.c_uint8 * 3),
        ("angle_rad", ctypes.c_float),
        ("offset_x", ctypes.c_int32),
        ("offset_y", ctypes.c_int32),
        ("upper_left_px", ctypes.c_float * 2),
        ("calib", ctypes.c_uint32),
        ("cups", CupCentre * MAX_CUPS),
    ]

    @staticmethod
    def type_name() -> str:
        return f"servo.CentreSet.v{SCHEMA}"

    def valid_cups(self):
        return list(self.cups[: min(self.count, MAX_CUPS)])


class VisionActive(ctypes.Structure):
    """Which vision instance's sets count (vision/active, one sample of history)."""

    _fields_ = [
        ("seq", ctypes.c_uint64),
        ("from_frame", ctypes.c_uint64),
        ("active", ctypes.c_uint32),
        ("previous", ctypes.c_uint32),
    ]

    @staticmethod
    def type_name() -> str:
        return f"servo.VisionActive.v{SCHEMA}"

    def for_frame(self, seq: int) -> int:
        return self.active if seq >= self.from_frame else self.previous


class ControlState(ctypes.Structure):
    """control-proc's estimate, once per frame (control/state)."""

    _fields_ = [
        ("seq", ctypes.c_uint64),
        ("frame_seq", ctypes.c_uint64),
        ("t_ns", ctypes.c_uint64),
        ("t_published_ns", ctypes.c_uint64),
        ("pos_um", ctypes.c_double * 2),
        ("vel_um_s", ctypes.c_double * 2),
        ("acc_um_s2", ctypes.c_double * 2),
        ("setpoint_um", ctypes.c_double * 2),
        ("tracking_um", ctypes.c_double * 2),
        ("sigma_um", ctypes.c_float * 2),
        ("angle_rad", ctypes.c_float),
        ("mode", ctypes.c_uint8),
        ("locked", ctypes.c_uint8),
        ("blind_frames", ctypes.c_uint16),
        ("cup_row", ctypes.c_int32),
        ("cup_col", ctypes.c_int32),
        ("segment", ctypes.c_uint32),
        ("purpose", ctypes.c_uint32),
        ("target_row", ctypes.c_int32),
        ("target_col", ctypes.c_int32),
        ("command_seq", ctypes.c_uint64),
    ]

    @staticmethod
    def type_name() -> str:
        return f"servo.ControlState.v{SCHEMA}"


# The layouts of shm-schema's compile-time asserts: a typo here fails at once, not as an
# IncompatibleTypes from iceoryx2.
for _t, _size, _align, _offsets in [
    (FrameHeader, 48, 8, {"width": 24, "mode": 40}),
    (CupCentre, 16, 4, {"state": 12}),
    (CentreSet, 336, 8,
     {"processing_ns": 40, "angle_rad": 56, "upper_left_px": 68, "cups": 80}),
    (VisionActive, 24, 8, {}),
    (ControlState, 160, 8, {"sigma_um": 112, "cup_row": 128, "command_seq": 152}),
]:  # fmt: skip
    assert ctypes.sizeof(_t) == _size, (_t.__name__, ctypes.sizeof(_t))
    assert ctypes.alignment(_t) == _align, (_t.__name__, ctypes.alignment(_t))
    for _f, _o in _offsets.items():
        assert getattr(_t, _f).offset == _o, (_t.__name__, _f)

FRAMES_PAYLOAD = iox2.Slice[ctypes.c_uint8]  # Rust's [u8]: type "u8", dynamic


def service_name(instance: str, suffix: str) -> str:
    return f"servo/{instance}/{suffix}"


def pubsub_exists(name: str) -> bool:
    return iox2.Service.does_exist(
        iox2.ServiceName.new(name),
        iox2.config.global_config(),
        iox2.MessagingPattern.PublishSubscribe,
        iox2.ServiceType.Ipc,
    )


def servo_instances() -> list:
    """Instances that have services right now (for the error message)."""
    found = set()
    try:
        for s in iox2.Service.list(iox2.config.global_config(), iox2.ServiceType.Ipc):
            name = s.name()  # a ServiceName
            name = name.to_string() if hasattr(name, "to_string") else str(name)
            parts = name.split("/")
            if len(parts) > 2 and parts[0] == "servo":
                found.add(parts[1])
    except Exception:  # listing is only for the message
        pass
    return sorted(found)


def describe_types(name: str) -> str:
    """The payload and user-header types an existing service was made with.

    The 0.10 bindings expose no static config of a service found by name, only its debug
    text (ServiceDetails' repr): the types are read from that, for the message alone.
    """
    try:
        details = iox2.Service.details(
            iox2.ServiceName.new(name),
            iox2.config.global_config(),
            iox2.MessagingPattern.PublishSubscribe,
            iox2.ServiceType.Ipc,
        )
        text = str(details)
        found = []
        for part in ("payload", "user_header"):
            m = re.search(
                part + r': TypeDetail \{\s*variant: (\w+),\s*type_name: [^{]*\{[^}]*data: "([^"]*)"'
                r"\s*\},\s*size: (\d+),\s*alignment: (\d+)",
                text,
            )
            if m:
                variant, tname, size, align = m.groups()
                found.append(
                    f"{part.replace('_', ' ')} {tname} ({size} B, align {align}, {variant})"
                )
        return ", ".join(found) if found else "types not readable"
    except Exception as e:  # only for the message
        return f"types not readable ({e!r})"


def open_subscriber(node, instance, suffix, payload, header=None):
    """Opens an existing service (never creates it) and a subscriber on it."""
    name = service_name(instance, suffix)
    builder = node.service_builder(iox2.ServiceName.new(name)).publish_subscribe(payload)
    if header is not None:
        builder = builder.user_header(header)
    try:
        service = builder.open()
    except iox2.PublishSubscribeOpenError as e:
        why = str(e)
        if "IncompatibleTypes" in why:
            ours = (
                f"payload {iox2.get_type_name(getattr(payload, '__args__', [payload])[0])}"
                + (f", user header {header.type_name()}" if header else "")
            )
            why += f": the service has {describe_types(name)}; watch.py speaks {ours}"
        raise RuntimeError(f"opening {name}: {why}") from None
    try:
        return service, service.subscriber_builder().create()
    except iox2.SubscriberCreateError as e:  # e.g. the service's max_subscribers reached
        raise RuntimeError(f"subscribing to {name}: {e}") from None


def drain(subscriber, copy, limit=10_000):
    """Every waiting sample, copied out of shared memory and released at once."""
    out = []
    while len(out) < limit:
        sample = subscriber.receive()
        if sample is None:
            break
        try:
            out.append(copy(sample))
        finally:
            sample.delete()
    return out


def copy_frame(sample):
    h = FrameHeader.from_buffer_copy(sample.user_header().contents)
    pixels = sample.payload()  # iox2.Slice of c_uint8, still in shared memory
    n = pixels.len()
    data = np.frombuffer(ctypes.string_at(pixels.as_ptr(), n), dtype=np.uint8)
    if h.width * h.height == n:
        data = data.reshape(h.height, h.width)
    return h, data


def copy_struct(kind):
    return lambda sample: kind.from_buffer_copy(sample.payload().contents)


class Watch:
    def __init__(self, args):
        self.args = args
        self.frames_rx = 0
        self.frame_gaps = 0  # frames lost between two received (seq jumps)
        self.last_frame = None  # FrameHeader
        self.recent_frames = collections.OrderedDict()  # seq -> (FrameHeader, pixels)
        self.sets_rx = 0
        self.last_set = None
        self.recent_sets = collections.OrderedDict()  # seq -> {instance: CentreSet}
        self.active = None  # VisionActive
        self.state = None  # ControlState
        self.states_rx = 0
        # Series for the plot (active instance's sets only).
        self.s_seq, self.s_t, self.s_mode, self.s_proc_us = [], [], [], []
        self.s_cup_x, self.s_cup_y = [], []
        self.t0_ns = None
        self.window_proc = []

    def active_instance(self, seq):
        return self.active.for_frame(seq) if self.active is not None else 0

    def on_frame(self, item):
        h, pixels = item
        if self.last_frame is not None and h.seq > self.last_frame.seq + 1:
            self.frame_gaps += h.seq - self.last_frame.seq - 1
        self.frames_rx += 1
        self.last_frame = h
        self.recent_frames[h.seq] = (h, pixels)
        while len(self.recent_frames) > 256:
            self.recent_frames.popitem(last=False)

    def on_set(self, cs):
        self.sets_rx += 1
        per_seq = self.recent_sets.setdefault(cs.seq, {})
        per_seq[cs.instance] = cs
        while len(self.recent_sets) > 2048:
            self.recent_sets.popitem(last=False)
        if cs.instance != self.active_instance(cs.seq):
            return  # a standby vision instance: its sets do not count
        self.last_set = cs
        if self.t0_ns is None:
            self.t0_ns = cs.t_exposure_ns
        self.window_proc.append(cs.processing_ns / 1e3)
        cups = cs.valid_cups()
        first = next((c for c in cups if c.state == MEASURED), None)
        self.s_seq.append(cs.seq)
        self.s_mode.append(cs.mode)
        self.s_t.append((cs.t_exposure_ns - self.t0_ns) / 1e9)
        self.s_proc_us.append(cs.processing_ns / 1e3)
        self.s_cup_x.append(first.x_px if first else np.nan)
        self.s_cup_y.append(first.y_px if first else np.nan)

    def status_line(self, t_s, frames_in_s):
        f = self.last_frame
        cs = self.last_set
        parts = [f"{t_s:6.1f} s", f"frames {frames_in_s:5d}/s (total {self.frames_rx}"]
        parts[-1] += f", lost {self.frame_gaps})" if self.frame_gaps else ")"
        if f is not None:
            parts.append(
                f"last seq {f.seq} {FRAME_MODES.get(f.mode, f.mode)} {f.width}x{f.height}"
            )
        else:
            parts.append("no frame yet")
        if cs is not None:
            cups = cs.valid_cups()
            meas = sum(c.state == MEASURED for c in cups)
            parts.append(
                f"cups {len(cups)} ({meas} measured) in set {cs.seq} from vision {cs.instance}"
            )
        else:
            parts.append("no centre set yet")
        if self.window_proc:
            w = self.window_proc
            parts.append(f"processing {sum(w) / len(w):.0f} µs mean, {max(w):.0f} max")
        if self.state is not None:
            parts.append(f"control {CONTROL_MODES.get(self.state.mode, self.state.mode)}")
        self.window_proc = []
        return " | ".join(parts)

    def matched(self):
        """The latest frame with a centre set of the instance that counted for it."""
        for seq in reversed(self.recent_frames):
            sets = self.recent_sets.get(seq)
            if sets:
                cs = sets.get(self.active_instance(seq)) or next(iter(sets.values()))
                return self.recent_frames[seq], cs
        return None, None


def plot(watch, args):
    import matplotlib

    if args.save:
        matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    frame, cs = watch.matched()
    if frame is None and watch.recent_frames:
        frame = next(reversed(watch.recent_frames.values()))  # no set for any: bare frame
    fig = plt.figure(figsize=(11, 8.5), layout="constrained")
    grid = fig.add_gridspec(3, 1, height_ratios=[2.2, 1, 1])
    ax_img = fig.add_subplot(grid[0])
    ax_proc = fig.add_subplot(grid[1])
    ax_x = fig.add_subplot(grid[2], sharex=ax_proc)
    fig.suptitle(f"servo instance {args.instance!r} seen from Python (iceoryx2)")

    if frame is not None:
        h, pixels = frame
        if pixels.ndim == 2:
            # imshow's default puts pixel (0, 0)'s centre at (0, 0): the servo convention.
            ax_img.imshow(pixels, cmap="gray", vmin=0, vmax=255, interpolation="nearest")
        title = (
            f"frame {h.seq}: {FRAME_MODES.get(h.mode, h.mode)} {h.width}×{h.height} at "
            f"({h.offset_x}, {h.offset_y}) on the sensor"
        )
        if cs is not None:
            cups = cs.valid_cups()
            for state, style, label in [
                (MEASURED, dict(marker="+", s=140, c="lime", linewidths=1.5), "measured"),
                (FILLED, dict(marker="x", s=80, c="red", linewidths=1.5), "filled from the grid"),
                (REJECTED, dict(marker="o", s=90, facecolors="none", edgecolors="yellow"), "rejected"),
            ]:  # fmt: skip
                pts = [(c.x_px, c.y_px) for c in cups if c.state == state]
                if pts:
                    xs, ys = zip(*pts)
                    ax_img.scatter(xs, ys, label=f"{label} ({len(pts)})", **style)
            title += (
                f" — {len(cups)} cups by vision {cs.instance} "
                f"({ALGORITHMS.get(cs.algorithm, cs.algorithm)}, "
                f"{cs.processing_ns / 1e3:.0f} µs)"
            )
            if cups:
                ax_img.legend(loc="upper left", bbox_to_anchor=(1.01, 1), fontsize=8)
        else:
            title += " — no centre set for it"
        ax_img.set_title(title, fontsize=10)
        ax_img.set_xlabel("x (px)")
        ax_img.set_ylabel("y (px)")
    else:
        ax_img.text(0.5, 0.5, "no frame received", ha="center", va="center")
        ax_img.set_axis_off()

    if watch.s_t:
        t = np.asarray(watch.s_t)
        mode = np.asarray(watch.s_mode)
        proc = np.asarray(watch.s_proc_us)
        cup_x, cup_y = np.asarray(watch.s_cup_x), np.asarray(watch.s_cup_y)
        for m, colour in [(1, "tab:orange"), (0, "tab:blue")]:
            sel = mode == m
            if not sel.any():
                continue
            name = "full frames (homing)" if m == 1 else "ROI (servoing)"
            ax_proc.plot(t[sel], proc[sel], ".", ms=2, color=colour,
                         label=f"{name}: median {np.median(proc[sel]):.0f} µs")
            ax_x.plot(t[sel], cup_x[sel], ".", ms=2, color=colour, label=f"x, {name}")
            ax_x.plot(t[sel], cup_y[sel], ".", ms=1, color=colour, alpha=0.35,
                      label=f"y, {name}")
        positive = proc[proc > 0]
        if positive.size and positive.max() > 20 * positive.min():
            ax_proc.set_yscale("log")  # full frames take ~100× an ROI's time
        ax_proc.set_ylabel("vision processing (µs)")
        ax_proc.set_title(
            f"{len(t)} centre sets of the active vision instance "
            "(history included: sets from before the watch began)", fontsize=10)
        ax_proc.legend(loc="upper right", fontsize=8)
        ax_x.set_ylabel("first measured cup (px)")
        ax_x.set_xlabel("exposure time since the first set (s)")
        ax_x.set_title("position of the first measured cup in its frame "
                       "(the cups scroll through the ROI)", fontsize=10)
        ax_x.legend(loc="upper right", fontsize=7, ncol=2)
    else:
        ax_proc.text(0.5, 0.5, "no centre set received", ha="center", va="center")

    save = args.save
    if not save and matplotlib.get_backend().lower() in ("agg", "pdf", "svg", "ps", "cairo"):
        save = f"watch-{args.instance}.png"  # no display: a window cannot open
        print(f"watch.py: no display for a window ({matplotlib.get_backend()}), saving instead")
    if save:
        fig.savefig(save, dpi=110)
        print(f"watch.py: wrote {save}")
    else:
        plt.show()


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--instance", default=DEFAULT_INSTANCE, help="servo instance (default line0)")
    p.add_argument("--frames", type=int, default=0, help="stop after N frames (0: until Ctrl-C or the instance stops)")
    p.add_argument("--save", metavar="PNG", help="write the plot to PNG (no window; Agg)")
    p.add_argument("--timeout", type=float, default=10.0, help="seconds to wait for the instance, its first frame and its first centre set (default 10)")
    p.add_argument("--poll-ms", type=float, default=2.0, help="polling period, ms (default 2; frames queue 4 deep)")
    p.add_argument("--nice", type=int, default=19, help="niceness to add to this process (default 19, 0: none)")
    args = p.parse_args(argv)  # fmt: skip

    # The ports never block a publisher (safe overflow), but this process still shares the
    # cores with the loop: at the lowest priority its polling and its final plot (about a
    # second of CPU) run only in the time the servo processes leave.
    if args.nice:
        os.nice(args.nice)

    iox2.set_log_level_from_env_or(iox2.LogLevel.Error)  # no "no config file" warning
    frames_name = service_name(args.instance, "camera/frames")
    centres_name = service_name(args.instance, "vision/centres")

    # Wait for the instance: watch.py may be started before `servo run`.
    t_start = time.monotonic()
    while not (pubsub_exists(frames_name) and pubsub_exists(centres_name)):
        if time.monotonic() - t_start > args.timeout:
            others = servo_instances()
            hint = (
                f" (instances with services now: {', '.join(others)})" if others else ""
            )
            print(
                f"watch.py: instance {args.instance!r} is not running: no service "
                f"{frames_name if not pubsub_exists(frames_name) else centres_name} after "
                f"{args.timeout:g} s; start it with `servo run --instance {args.instance}`{hint}",
                file=sys.stderr,
            )
            return 2
        time.sleep(0.05)

    # The default global config, as the Rust side (Config::global_config()). Named as an
    # observer (servo/<instance>/observer/...), which servo does not count among the
    # instance's own nodes, nor the services it subscribes to as left behind.
    # Signals are Python's (Ctrl-C raises KeyboardInterrupt).
    node = (
        iox2.NodeBuilder.new()
        .name(iox2.NodeName.new(f"servo/{args.instance}/observer/python-{os.getpid()}"))
        .signal_handling_mode(iox2.SignalHandlingMode.Disabled)
        .create(iox2.ServiceType.Ipc)
    )
    try:
        frames_svc, frames = open_subscriber(
            node, args.instance, "camera/frames", FRAMES_PAYLOAD, FrameHeader
        )
        centres_svc, centres = open_subscriber(node, args.instance, "vision/centres", CentreSet)
    except RuntimeError as e:
        print(f"watch.py: {e}", file=sys.stderr)
        return 3
    extras = {}
    for suffix, kind in [("vision/active", VisionActive), ("control/state", ControlState)]:
        try:
            extras[suffix] = open_subscriber(node, args.instance, suffix, kind)
        except RuntimeError as e:  # optional: only for the status line
            print(f"watch.py: {e} (going on without it)", file=sys.stderr)
    print(
        f"watch.py: watching {frames_name} and {centres_name}"
        + (f" (+ {', '.join(extras)})" if extras else ""),
        flush=True,
    )

    # SIGTERM ends the watch like Ctrl-C.
    def on_term(*_):
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, on_term)

    w = Watch(args)
    cpu0 = time.process_time()
    poll_s = args.poll_ms / 1e3
    t_open = time.monotonic()
    t_report = t_open + 1.0
    t_check = t_open
    seen_publisher = False
    frames_at_report = 0
    reason = None
    try:
        while True:
            for item in drain(frames, copy_frame):
                w.on_frame(item)
            if "vision/active" in extras:
                for va in drain(extras["vision/active"][1], copy_struct(VisionActive)):
                    w.active = va
            for cs in drain(centres, copy_struct(CentreSet)):
                w.on_set(cs)
            if "control/state" in extras:
                states = drain(extras["control/state"][1], copy_struct(ControlState))
                if states:
                    w.states_rx += len(states)
                    w.state = states[-1]
            now = time.monotonic()
            if args.frames and w.frames_rx >= args.frames:
                reason = f"{w.frames_rx} frames received"
                break
            if now >= t_report:
                print(w.status_line(now - t_open, w.frames_rx - frames_at_report), flush=True)
                frames_at_report = w.frames_rx
                t_report += 1.0
                if now - t_start > args.timeout and (w.frames_rx == 0 or w.sets_rx == 0):
                    break  # reported below
            if now >= t_check:
                # The instance stopping: no publisher left on frames nor on centres (a
                # restarted camera-proc or one vision instance leaves the other). Our
                # subscribers keep the services alive: let them go at once, so that servo
                # finds none left behind when it checks.
                t_check = now + 0.05
                publishers = (
                    frames_svc.dynamic_config.number_of_publishers
                    + centres_svc.dynamic_config.number_of_publishers
                )
                if publishers:
                    seen_publisher = True
                elif seen_publisher:  # not before the instance's first one is up
                    reason = "the instance stopped (no publisher left)"
                    break
            time.sleep(poll_s)
    except KeyboardInterrupt:
        reason = "interrupted"
    # Release the ports and the node now, so that the services go with the instance.
    del frames, centres, frames_svc, centres_svc, extras
    del node

    cpu_s = time.process_time() - cpu0
    print(
        f"watch.py: {reason or 'stopped'}: {w.frames_rx} frames ({w.frame_gaps} lost between "
        f"received ones), {w.sets_rx} centre sets, {w.states_rx} control states in "
        f"{time.monotonic() - t_open:.1f} s, {cpu_s:.2f} s of CPU"
    )
    failure = None
    if reason is None and (w.frames_rx == 0 or w.sets_rx == 0):
        reason = f"timed out after {args.timeout:g} s"
    if w.frames_rx == 0:
        failure = f"no frame arrived on {frames_name} ({reason})"
    elif w.sets_rx == 0:
        failure = f"no centre set arrived on {centres_name} ({reason})"
    if failure:
        print(f"watch.py: {failure}", file=sys.stderr)
    if w.frames_rx or w.sets_rx:
        plot(w, args)
    return 1 if failure else 0


if __name__ == "__main__":
    sys.exit(main())
