"""Render the live view's scene with matplotlib 3D: ``python -m sim.live_render [--url
ws://127.0.0.1:8765] [--listen-s 3] --out docs/img/live-3d.png``.

Threads: asyncio on the main thread, then matplotlib (Agg). A stand-in for the Foxglove app's 3D
panel where the app cannot run: it connects to a running ``flightd-sim --live`` with
:class:`sim.live_client.LiveClient`, listens ``--listen-s`` seconds, decodes the messages with the
schemas the server advertises and draws the latest of each: vehicle frames with their body
models, trails, references, safety discs, the target, its path and the formation circle. Frames
ENU, fixed frame ``world``.
"""

from __future__ import annotations

import argparse
import asyncio
import math
import sys
import time

import numpy as np


async def collect(url: str, listen_s: float) -> tuple[dict[str, dict], dict[str, dict]]:
    """``(transforms by child frame, scene entities by id)``: the latest of each."""
    from sim.live_client import LiveClient

    tfs: dict[str, dict] = {}
    ents: dict[str, dict] = {}
    async with LiveClient(url) as c:
        await c.subscribe([t for t in c.channels if t.endswith("/tf") or t.startswith("/scene/")])
        deadline = time.monotonic() + listen_s

        async def run():
            async for topic, _ns, payload in c.messages():
                msg = c.decode(topic, payload)
                if topic.endswith("/tf"):  # FrameTransforms, or one FrameTransform
                    for tf in msg.get("transforms", [msg]):
                        tfs[tf["child_frame_id"]] = tf
                else:
                    for e in msg.get("entities", []):
                        ents[e["id"]] = e
                if time.monotonic() > deadline:
                    return

        await asyncio.wait_for(run(), listen_s + 10.0)
    return tfs, ents


def _vec(d: dict, keys=("x", "y", "z")) -> np.ndarray:
    return np.array([float(d.get(k, 0.0)) for k in keys])


def _rot(q: dict) -> np.ndarray:
    x, y, z, w = (float(q.get(k, 0.0)) for k in ("x", "y", "z", "w"))
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def render(tfs: dict[str, dict], ents: dict[str, dict], out: str, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    frames = {"world": (np.zeros(3), np.eye(3))}
    for child, tf in tfs.items():
        frames[child] = (_vec(tf.get("translation", {})), _rot(tf.get("rotation", {})))

    def to_world(frame: str, pts: np.ndarray) -> np.ndarray:
        p, r = frames.get(frame, frames["world"])
        return pts @ r.T + p

    def colour(c: dict, default=(0.3, 0.3, 0.3)):
        if not c:
            return (*default, 1.0)
        return (*tuple(float(c.get(k, 0.0)) for k in ("r", "g", "b")), float(c.get("a", 1.0)))

    fig = plt.figure(figsize=(10, 8), dpi=110)
    ax = fig.add_subplot(projection="3d")
    allpts = []
    for ident, e in sorted(ents.items()):
        frame = e.get("frame_id", "world")
        for line in e.get("lines", []):
            pts = np.array([_vec(p) for p in line.get("points", [])])
            if len(pts) < 2:
                continue
            pose = line.get("pose", {})
            pts = pts @ _rot(pose.get("orientation", {"w": 1.0})).T + _vec(pose.get("position", {}))
            w = to_world(frame, pts)
            kind = line.get("type", "LINE_STRIP")
            c = colour(line.get("color", {}))
            lw = 1.0 if ident.endswith("/trail") else 2.0
            if kind == "LINE_LIST":
                for a, b in zip(w[0::2], w[1::2], strict=False):
                    ax.plot(*np.column_stack((a, b)), color=c, lw=2.5)
            else:
                if kind == "LINE_LOOP":
                    w = np.vstack((w, w[:1]))
                ls = "--" if ident == "formation/circle" else "-"
                ax.plot(w[:, 0], w[:, 1], w[:, 2], color=c, lw=lw, ls=ls)
            allpts.append(w)
        for cyl in e.get("cylinders", []):
            pose = cyl.get("pose", {})
            centre = to_world(frame, _vec(pose.get("position", {}))[None, :])[0]
            r = float(cyl.get("size", {}).get("x", 0.0)) / 2.0
            a = np.linspace(0, 2 * math.pi, 48)
            ring = centre + np.column_stack((r * np.cos(a), r * np.sin(a), np.zeros_like(a)))
            c = colour(cyl.get("color", {}))
            if ident.endswith("/safety"):
                ax.plot(ring[:, 0], ring[:, 1], ring[:, 2], color=c[:3], lw=0.8, alpha=0.6)
            else:
                ax.plot(ring[:, 0], ring[:, 1], ring[:, 2], color=c[:3], lw=1.0)
        for s in e.get("spheres", []):
            p = to_world(frame, _vec(s.get("pose", {}).get("position", {}))[None, :])[0]
            ax.scatter(*p, color=colour(s.get("color", {}))[:3], s=40, marker="o", depthshade=False)
            allpts.append(p[None, :])
        for arrow in e.get("arrows", []):
            pose = arrow.get("pose", {})
            o = to_world(frame, _vec(pose.get("position", {}))[None, :])[0]
            _p, r = frames.get(frame, frames["world"])
            d = r @ _rot(pose.get("orientation", {"w": 1.0})) @ np.array([1.0, 0.0, 0.0])
            n = float(arrow.get("shaft_length", 0.2)) + float(arrow.get("head_length", 0.08))
            ax.quiver(*o, *(d * n), color=colour(arrow.get("color", {}))[:3], lw=2.0, arrow_length_ratio=0.35)
        for cube in e.get("cubes", []):
            p = to_world(frame, _vec(cube.get("pose", {}).get("position", {}))[None, :])[0]
            ax.scatter(*p, color=colour(cube.get("color", {}))[:3], s=120, marker="s", depthshade=False)
            allpts.append(p[None, :])
        for text in e.get("texts", []):
            p = to_world(frame, _vec(text.get("pose", {}).get("position", {}))[None, :])[0]
            ax.text(*p, text.get("text", ""), color=colour(text.get("color", {}))[:3], fontsize=9)
    if allpts:
        pts = np.vstack(allpts)
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        mid, half = (lo + hi) / 2.0, max(float(np.max(hi - lo)) / 2.0, 1.0) + 0.3
        ax.set_xlim(mid[0] - half, mid[0] + half)
        ax.set_ylim(mid[1] - half, mid[1] + half)
        ax.set_zlim(0.0, max(2.0 * half, hi[2] + 0.3))
    ax.set_xlabel("x east [m]")
    ax.set_ylabel("y north [m]")
    ax.set_zlabel("z up [m]")
    ax.view_init(elev=32, azim=-60)
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m sim.live_render", description=__doc__.split("\n\n")[0])
    ap.add_argument("--url", default="ws://127.0.0.1:8765")
    ap.add_argument("--listen-s", type=float, default=3.0)
    ap.add_argument("--out", required=True, metavar="PNG")
    ap.add_argument(
        "--title",
        default="flightd-sim --live: the live view's messages rendered with matplotlib (not the app)",
    )
    args = ap.parse_args(argv)
    try:
        tfs, ents = asyncio.run(collect(args.url, args.listen_s))
    except (TimeoutError, OSError, RuntimeError) as e:
        print(f"live_render: cannot read {args.url}: {e}", file=sys.stderr)
        return 1
    render(tfs, ents, args.out, args.title)
    print(f"{args.out}: {len(tfs)} frames, {len(ents)} entities")
    return 0


if __name__ == "__main__":
    sys.exit(main())
