"""The thesis's published numbers, with where they are printed, for the reproduce table."""

# Table 3.1: control performance of the two controllers (2-DOF arm, Chapter 3).
TABLE_3_1 = {
    "rise": {
        "weights": [1.9550, -4.0293, 2.9487, 2.4950, 0.9946, 0.9915, 0.9828, 0.4999],
        "ce": 0.0771,
        "rmse": 0.2073,
        "energy": 2.4767e6,
    },
    "tv_rise": {
        "weights": [1.9687, -4.0166, 3.0277, 2.4987, 0.9996, 0.9998, 0.9996, 0.4991],
        "ce": 0.0450,
        "rmse": 0.2072,
        "energy": 2.4637e6,
    },
}

# Section 4.4.2: tracking RMSE without and with the disturbance observer, its reduction ("66 %"),
# and the observer's convergence ("accurately observed just after about 0.5 seconds").
CHAPTER_4 = {
    "rmse_no_ndo": 2.38,
    "rmse_ndo": 0.81,
    "rmse_reduction": 0.66,
    "ndo_convergence_time": 0.5,
}
