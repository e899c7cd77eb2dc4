"""Bearing-only tracking of a constant-turn target from an observer circling the origin: a
banana-shaped belief over the target's position, velocity and turn rate, where the UKF and
the EKF fail; a flow over the full state against them and the particle filter.

    python examples/bearing_only.py --out DIR [--iterations 1500] [--trajectories 1000]

The system is flowbelief's shipped one (``flowbelief.systems.bearing``, 40 lines of model);
``--system bearing-only`` names it on the command line, and ``--set system.KEY=VALUE``
changes its parameters (e.g. ``system.bearing_std=0.05``).
"""

from flowbelief.experiments.systems import main

if __name__ == "__main__":
    main("bearing-only", __doc__)
