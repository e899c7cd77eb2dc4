"""The vehicle: the kinematic bicycle model of the paper and its simulator.

``model`` (the parameters ``VehicleConfig``, the transition and its time grid),
``simulator`` (seeded vectorized simulation, block-by-block files).
"""
