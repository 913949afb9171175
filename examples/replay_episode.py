"""Turn an episode folder into a replay page and a Fig. 5-style plot.

    python examples/replay_episode.py out/demo                 # -> out/demo/replay.html, plot.png
    python examples/replay_episode.py out/demo --decimation 2 --html /tmp/r.html

The page is one self-contained file: open it in a browser directly, or serve
its folder with any static server (``python -m http.server -b 127.0.0.1``).
Append ``#t=12.5`` to the URL to open it paused at t = 12.5 s.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from evtele.viz import plot_episode, write_replay_html


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("episode_dir", type=Path, help="folder with episode.npz and summary.json")
    ap.add_argument("--html", type=Path, help="replay page (default: EPISODE_DIR/replay.html)")
    ap.add_argument("--png", type=Path, help="plot (default: EPISODE_DIR/plot.png)")
    ap.add_argument(
        "--decimation",
        default="auto",
        help="a robot keyframe every N logged steps, or 'auto' (default)",
    )
    args = ap.parse_args(argv)
    decimation = args.decimation if args.decimation == "auto" else int(args.decimation)
    html = write_replay_html(
        args.episode_dir, args.html or args.episode_dir / "replay.html", decimation=decimation
    )
    png = plot_episode(args.episode_dir, args.png or args.episode_dir / "plot.png")
    print(f"replay: {html} ({html.stat().st_size / 1e6:.1f} MB)")
    print(f"plot:   {png}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
