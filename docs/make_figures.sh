#!/usr/bin/env bash
# Regenerate the README figures: the paper's arm with a stable law (Gamma_fb = -0.5, feedforward on the
# acceleration error only), then `ilcrun report` into docs/figures (fig_*.png and index.md).
# Re-runnable: the run replaces results/readme_case.h5 (--force) and the report overwrites its own files only.
# Use another ilcrun with ILCRUN=/path/to/ilcrun docs/make_figures.sh
set -euo pipefail
cd "$(dirname "$0")/.."
ILCRUN=${ILCRUN:-ilcrun}

"$ILCRUN" run configs/two_link.yaml \
    --set controller.feedback.scale=-0.5 \
    --set 'controller.feedforward.upsilon=[0,0,1]' \
    -o results/readme_case.h5 --force -q
"$ILCRUN" report results/readme_case.h5 -o docs/figures --format png
