"""The paper's published numbers, in one place (Appl. Sci. 2020, 10(21), 7757).

Used by the benchmark and the tests, and checked against the shipped
``paper-robot`` configs so that those stay the paper's values.
"""

from __future__ import annotations

from ffotsmc_cli.control.controller import Orders

#: Section 2.1: identified diagonal Mo (kg m^2) and Co (N m s/rad) of the paper's arm.
MO = (0.213, 1.159, 0.171, 0.328, 0.0643, 0.057, 0.0640)
CO = (2.47, 10.359, 0.849, 2.210, 0.555, 0.560, 0.560)

#: Section 4.2.1: gains of (27) per joint (lambda1 = eta).
GAINS_7DOF = {
    "lambda1": (21, 14, 35.5, 20, 100, 34, 31),
    "eta": (21, 14, 35.5, 20, 100, 34, 31),
    "k1": (10, 7, 8, 7.5, 8, 9.5, 10),
    "k2": (0.14, 0.15, 0.21, 0.165, 0.4, 0.25, 0.31),
    "k3": (0.01, 0.03, 0.01, 0.02, 0.01, 0.02, 0.1),
}

#: Section 4.2.1: FFOTSMCSPO's per-joint beta and r1 = r2. alpha is not given
#: there; Table 1's 0.7 is assumed.
FFOTSMC_ORDERS_7DOF = Orders(
    beta=(0.9, 0.93, 0.92, 0.93, 0.9, 0.92, 0.9),
    alpha=0.7,
    r1=(0.9, 0.9, 0.9, 0.89, 0.9, 0.89, 0.9),
    r2=(0.9, 0.9, 0.9, 0.89, 0.9, 0.89, 0.9),
)
