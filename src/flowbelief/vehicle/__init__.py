"""The vehicle: the kinematic bicycle model of the paper and its simulator.

``simulator`` (configuration, seeded vectorized simulation, block-by-block files).
"""
