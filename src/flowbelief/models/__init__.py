"""The learned estimators: conditioning networks and their heads.

``base`` (standardization + conditioner + head, the belief model), ``conditioners``,
``flows`` (the conditional flow from zuko parts), ``fused`` and ``native`` (the paper's
affine flow in few tensor operations, and compiled kernels), ``mdn`` and ``cvae``.
"""
