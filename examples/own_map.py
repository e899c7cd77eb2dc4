"""Global localization in your own map, through the command line alone: a map as ROS's
map_server saves it (a YAML and a PNG), simulated runs of a robot with odometry and a
36-beam laser in it, a flow over its pose (x, y, heading) and Monte Carlo localization (the
particle filter), scored on the same held-out pairs.

    python examples/own_map.py --out DIR [--iterations 1500] [--trajectories 500]
        [--particles 4096]

The map here is drawn in a few lines (a room with two pillars); a map made with ROS tools
(``map_saver``) is used the same way: ``--map my_map.yaml``.
"""

import argparse
import subprocess
import sys
from pathlib import Path

import numpy as np

from flowbelief.maps import OccupancyMap
from flowbelief.maps.ros import save_ros_map


def flowbelief(*args: str) -> str:
    """Run ``flowbelief ARGS`` and return what it prints."""
    done = subprocess.run([sys.executable, "-m", "flowbelief", *args], check=True,
                          capture_output=True, text=True)
    return done.stdout


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--iterations", type=int, default=1500)
    parser.add_argument("--trajectories", type=int, default=500)
    parser.add_argument("--particles", type=int, default=4096)
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    walls = np.zeros((50, 80), bool)  # 8 m x 5 m at 0.1 m per cell, row 0 at the bottom
    walls[:2], walls[-2:], walls[:, :2], walls[:, -2:] = True, True, True, True
    walls[20:30, 20:26], walls[10:16, 55:65] = True, True  # two pillars, not symmetric
    map_file = args.out / "room.yaml"
    save_ros_map(OccupancyMap(walls, ~walls, 0.1, (0.0, 0.0), "room"), map_file, "png")
    data, out = str(args.out / "runs.h5"), args.out
    flowbelief("simulate", "localization", "--map", str(map_file), "--trajectories",
               str(args.trajectories), "--horizon", "4", "--out", data, "--force")
    common = ["--data", data, "--task", "filter", "--force"]
    flowbelief("train", *common, "--model", "pf", "--set",
               f"model.options.particles={args.particles}", "--out", str(out / "mcl"))
    flowbelief("train", *common, "--iterations", str(args.iterations), "--out",
               str(out / "flow"))
    print(flowbelief("evaluate", str(out / "flow"), "--against", str(out / "mcl"),
                     "--coverage-contexts", "200"))


if __name__ == "__main__":
    main()
