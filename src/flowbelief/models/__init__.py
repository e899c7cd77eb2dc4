"""The learned estimators: conditioning networks and their heads.

``base`` (standardization + conditioner + head, the belief model), ``conditioners``,
``flows`` (the conditional flow from zuko parts), ``circular`` (the flow for targets with
angles, on ``R^k x (S^1)^m``), ``fused`` and ``native`` (the paper's affine flow in few
tensor operations, and compiled kernels), ``mdn`` and ``cvae``.
"""
