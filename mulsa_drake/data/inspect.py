"""Looking at a dataset: summary numbers (``mulsa dataset info``) and episode videos
(``mulsa dataset view``: camera | both tactile images | scrolling log-mel, with the
action as an overlay)."""

from __future__ import annotations

from collections import Counter, defaultdict
from pathlib import Path

import cv2
import numpy as np

from mulsa_drake.data.store import Dataset, EpisodeRecord

AXES = {"packing": ("x", "y", "z"), "pouring": ("x", "phi")}


def summarize(ds: Dataset) -> dict:
    """Episodes per condition, durations, success rate (including failed attempts), and
    the action histogram (per axis counts of -1 / 0 / +1, and per joint class)."""
    per = defaultdict(lambda: {"episodes": 0, "successes": 0, "failed": 0, "durations": []})
    hist = defaultdict(Counter)
    classes = Counter()
    axes = AXES.get(ds.task, ())
    for rec in ds.episodes():
        c = per[rec.attrs["condition"]]
        c["episodes"] += 1
        c["successes"] += bool(rec.attrs.get("success"))
        c["durations"].append(float(rec.attrs.get("sim_time", 0.0)))
        a = rec.array("action")
        for i, name in enumerate(axes[: a.shape[1]]):
            hist[name].update(int(v) for v in a[:, i])
        weights = 3 ** np.arange(a.shape[1] - 1, -1, -1)
        classes.update(int(k) for k in ((a.astype(int) + 1) @ weights))
    for f in ds.failed():
        per[f["condition"]]["failed"] += 1
    out = {"task": ds.task, "root": str(ds.root), "conditions": {}, "action_histogram": {},
           "action_classes": dict(sorted(classes.items()))}
    total_ok = total = 0
    for cond, c in sorted(per.items()):
        d = np.asarray(c["durations"]) if c["durations"] else np.zeros(0)
        attempts = c["episodes"] + c["failed"]
        out["conditions"][cond] = {
            "episodes": c["episodes"], "failed_attempts": c["failed"],
            "success_rate": c["successes"] / attempts if attempts else float("nan"),
            "duration_mean_s": float(d.mean()) if d.size else float("nan"),
            "duration_min_s": float(d.min()) if d.size else float("nan"),
            "duration_max_s": float(d.max()) if d.size else float("nan"),
        }
        total_ok += c["successes"]
        total += attempts
    out["episodes"] = sum(c["episodes"] for c in out["conditions"].values())
    out["success_rate"] = total_ok / total if total else float("nan")
    for name in axes:
        out["action_histogram"][name] = {str(k): hist[name].get(k, 0) for k in (-1, 0, 1)}
    return out


def format_summary(s: dict) -> str:
    lines = [f"dataset {s['root']}  task {s['task']}  episodes {s['episodes']}  "
             f"success rate {s['success_rate']:.2f} (failed attempts included)", "",
             "| condition | episodes | failed attempts | success rate | duration mean (min-max) s |",
             "| --- | --- | --- | --- | --- |"]
    for cond, c in s["conditions"].items():
        lines.append(f"| {cond} | {c['episodes']} | {c['failed_attempts']} | {c['success_rate']:.2f} | "
                     f"{c['duration_mean_s']:.1f} ({c['duration_min_s']:.1f}-{c['duration_max_s']:.1f}) |")
    lines += ["", "action histogram (ticks per value)", "| axis | -1 | 0 | +1 |", "| --- | --- | --- | --- |"]
    for name, h in s["action_histogram"].items():
        lines.append(f"| {name} | {h['-1']} | {h['0']} | {h['1']} |")
    return "\n".join(lines)


def _latest_index(times: np.ndarray, t: float) -> int:
    return max(0, int(np.searchsorted(times, t + 1e-9, side="right")) - 1)


def render_episode_video(rec: EpisodeRecord, out: str | Path, *, fps: float = 10.0,
                         spectrogram_window_s: float = 4.0) -> Path:
    """camera | left tactile | right tactile over a scrolling log-mel, action overlaid."""
    from mulsa_drake.audio import log_mel_spectrogram, resample
    from mulsa_drake.media import AtomicVideoWriter, label

    g = rec.group()
    task = rec.attrs["task"]
    tick_t = g["action.timestamp"][...]
    actions = g["action"][...]
    cam_t = g["observation.images.camera.timestamp"][...] if "observation.images.camera" in g else None
    tac_t = g["observation.images.tactile.timestamp"][...] if "observation.images.tactile_left" in g else None
    audio = g["observation.audio"][...] if "observation.audio" in g else None
    rate = (rec.attrs.get("rates") or {}).get("audio_hz") or 44100
    H = 240
    mel = None
    if audio is not None and audio.size:
        x16 = resample(audio.astype(np.float64), int(rate), 16000)
        mel = np.asarray(log_mel_spectrogram(x16, 16000))  # (64, frames), 10 ms hop
        lo, hi = np.percentile(mel, 1), mel.max()
        mel_img = np.clip((mel - lo) / max(hi - lo, 1e-9), 0, 1)
        mel_rgb = cv2.applyColorMap((mel_img * 255).astype(np.uint8)[::-1], cv2.COLORMAP_MAGMA)[..., ::-1]
    writer = None
    duration = float(rec.attrs.get("sim_time", tick_t[-1] if len(tick_t) else 0.0))
    n_frames = int(np.floor(duration * fps)) + 1
    try:
        for k in range(n_frames):
            t = k / fps
            tiles = []
            if cam_t is not None:
                tiles.append(cv2.resize(g["observation.images.camera"][_latest_index(cam_t, t)], (320, H)))
            if tac_t is not None:
                i = _latest_index(tac_t, t)
                for side in ("left", "right"):
                    img = g[f"observation.images.tactile_{side}"][i]
                    tiles.append(label(cv2.resize(img, (320, H)), f"tactile {side}"))
            top = np.concatenate(tiles, axis=1) if tiles else np.zeros((H, 320, 3), np.uint8)
            a = actions[_latest_index(tick_t, t)] if len(tick_t) else []
            names = AXES.get(task, ())
            text = "action " + " ".join(f"{n}{'+' if v > 0 else '-' if v < 0 else '0'}" for n, v in zip(names, a))
            top = label(top, f"t={t:5.1f}s  {text}")
            width = top.shape[1]
            if mel is not None:
                frames = int(spectrogram_window_s * 100)
                end = int(round(t * 100))
                strip = np.zeros((64, frames, 3), np.uint8)
                lo_f = max(0, end - frames)
                chunk = mel_rgb[:, lo_f:end]
                if chunk.shape[1]:
                    strip[:, frames - chunk.shape[1]:] = chunk
                bottom = label(cv2.resize(strip, (width, 120), interpolation=cv2.INTER_NEAREST),
                               f"log-mel, last {spectrogram_window_s:.0f} s")
                frame = np.concatenate([top, bottom], axis=0)
            else:
                frame = top
            if writer is None:
                writer = AtomicVideoWriter(out, fps, frame.shape[1::-1])
            writer.write(frame)
    except BaseException:
        if writer is not None:
            writer.abort()
        raise
    return writer.close()


def export_wav(rec: EpisodeRecord, out: str | Path) -> Path:
    from mulsa_drake.audio import write_wav

    rate = int((rec.attrs.get("rates") or {}).get("audio_hz") or 44100)
    return write_wav(out, rec.array("observation.audio"), rate)
