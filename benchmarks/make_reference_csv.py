"""Write configs/from_file_reference.csv, the sample reference of configs/from_file.yaml.

Two minimum-jerk moves of the tip orientation, 0 -> pi/4 in [0, 2] s and pi/4 -> pi/2 in [3, 4.5] s, held until
6 s, sampled every 20 ms (301 samples, values only: ilcrun computes the derivatives with its interpolating cubic
spline). Run from the repository root: ``python benchmarks/make_reference_csv.py``.
"""

from pathlib import Path

import numpy as np

from ilcrun.reference.min_jerk import min_jerk


def samples() -> tuple[np.ndarray, np.ndarray]:
    t = np.round(np.arange(301) * 0.02, 10)
    y = min_jerk(t, [0.0], [np.pi / 4], 2.0, order=0)[:, 0, 0]
    late = t >= 3.0
    y[late] = min_jerk(t[late] - 3.0, [np.pi / 4], [np.pi / 2], 1.5, order=0)[:, 0, 0]
    return t, y


if __name__ == "__main__":
    t, y = samples()
    out = Path(__file__).resolve().parent.parent / "configs" / "from_file_reference.csv"
    lines = ["# tip orientation y [rad] against t [s]: written by benchmarks/make_reference_csv.py", "t,y"]
    lines += [f"{a:.2f},{b:.17g}" for a, b in zip(t, y)]
    out.write_text("\n".join(lines) + "\n")
    print(f"wrote {out} ({t.size} samples)")
