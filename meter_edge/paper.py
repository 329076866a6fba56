"""The paper's tables (METER.tex, Tables I, III, IV): the one place these figures live. Torch-free.

The paper's fps per board live with each board's other facts, in profiles/*.toml.

Source: ../shared/spec/paper_results.json "accuracy" (a test compares the two). RMSE in metres;
NYU Depth v2 test set (654 images, cap 10 m) and KITTI Eigen split (697 images, cap 80 m,
evaluated on the crop where LiDAR points exist).
"""
from typing import Dict, Optional

PAPER_ACCURACY = {
    "nyu": {"s": {"rmse_m": 0.471, "rel": 0.134, "delta1": 0.831},
            "xs": {"rmse_m": 0.522, "rel": 0.154, "delta1": 0.793},
            "xxs": {"rmse_m": 0.580, "rel": 0.174, "delta1": 0.744}},
    "kitti": {"s": {"rmse_m": 4.603, "rel": 0.126, "delta1": 0.829},
              "xs": {"rmse_m": 4.671, "rel": 0.128, "delta1": 0.827},
              "xxs": {"rmse_m": 5.157, "rel": 0.156, "delta1": 0.782}},
}  # type: Dict[str, Dict[str, Dict[str, float]]]

# Trainable parameters (millions) and the MAC column (G, the paper's counting convention, see
# meter_edge.macs) at the datasets' input sizes.
PAPER_PARAMS_M = {"s": 3.29, "xs": 1.45, "xxs": 0.71}
PAPER_MACS_G = {
    "nyu": {"s": 0.975, "xs": 0.579, "xxs": 0.186},
    "kitti": {"s": 2.432, "xs": 1.444, "xxs": 0.464},
}  # type: Dict[str, Dict[str, float]]

PAPER_TEST_SETS = {"nyu": "NYU Depth v2 test (654 images, cap 10 m)",
                   "kitti": "KITTI Eigen test (697 images, cap 80 m, LiDAR crop)"}


def paper_accuracy(variant: str, dataset: str) -> Optional[Dict[str, float]]:
    """The paper's RMSE (m), REL and delta1 for METER-``variant`` on ``dataset``, or None."""
    return PAPER_ACCURACY.get(str(dataset).lower(), {}).get(str(variant).lower())
