"""How small the whole-run rms force-estimate error of a step push can be, from the encoders alone.

An estimator that sees only the encoder counts learns of a step of the operator's force no
earlier than the first count change it causes. Before that the error is the whole step. This
script takes the handle at rest at ``--pose``, the step ``--force`` [N] in x, the device file's
mass matrix and encoder resolution, no friction (friction only delays the motion), and draws
the encoders' grid phases uniformly (as the realistic profile does); it prints the time to the
first count change of any joint and the whole-run rms error of an oracle that knows the
step's size exactly from that tick on, for ``--steps`` steps over a ``--duration`` s run (the
``push-x`` scenario: 3 N on at 0.5 s and off at 2.5 s of a 4 s run). Every real estimator
needs more than one count to tell a force from noise, so its error is larger.

    .venv/bin/python benchmarks/estimate_bound.py [--force 3] [--steps 2] [--duration 4]
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np

from munin_cli.model.dynamics import mass_matrix
from munin_cli.model.kinematics import inverse_jacobian
from munin_cli.model.params import load_device

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--device-file", default=str(ROOT / "data" / "devices" / "munin.toml"))
    ap.add_argument("--force", type=float, default=3.0, help="step of the force in x [N]")
    ap.add_argument("--steps", type=int, default=2, help="steps in the run (on and off)")
    ap.add_argument("--duration", type=float, default=4.0, help="run length [s]")
    ap.add_argument("--pose", type=float, nargs=3, default=(0.0, 0.0, 0.0), help="theta [rad], x, y [m]")
    ap.add_argument("--draws", type=int, default=200_000)
    args = ap.parse_args()

    dev = load_device(args.device_file)
    p = np.array(args.pose, dtype=float)
    M = mass_matrix(dev, p)
    acc = np.linalg.solve(M, np.array([0.0, args.force, 0.0]))
    qdd = np.abs(inverse_jacobian(dev.geometry, p) @ acc)  # joint accelerations [rad/s^2]
    count_rad = 2 * math.pi / dev.sensing.counts_per_joint_rev(dev.actuation.gear_ratio)
    rng = np.random.default_rng(0)
    phase = rng.uniform(0.0, 1.0, (args.draws, 4)) * count_rad  # distance to the next count edge
    t_first = np.sqrt(2.0 * phase / qdd).min(axis=1)
    e2 = args.force**2 * t_first.mean() * args.steps
    print(f"estimate_bound: {args.force:g} N step in x at {tuple(args.pose)}: one count {count_rad * 1e3:.3f} mrad, "
          f"first count change after {t_first.mean() * 1e3:.2f} ms mean ({np.median(t_first) * 1e3:.2f} ms median)")
    print(f"estimate_bound: an oracle knowing the step from that tick: integral of e^2 {e2:.4f} N^2 s over {args.steps} steps, "
          f"whole-run rms over {args.duration:g} s >= {math.sqrt(e2 / args.duration):.3f} N")


if __name__ == "__main__":
    main()
