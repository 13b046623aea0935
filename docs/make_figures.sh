#!/usr/bin/env bash
# Regenerate the README figures: the shipped paper case (configs/two_link.yaml), then `ilcrun report` into
# docs/figures (fig_*.png and index.md), and the stiffness/recovery trade-off plot of the paper-case search.
# Re-runnable: the run replaces results/two_link.h5 (--force) and the report overwrites its own files only.
# Use another ilcrun with ILCRUN=/path/to/ilcrun docs/make_figures.sh
set -euo pipefail
cd "$(dirname "$0")/.."
ILCRUN=${ILCRUN:-ilcrun}

"$ILCRUN" run configs/two_link.yaml -o results/two_link.h5 --force -q
"$ILCRUN" report results/two_link.h5 -o docs/figures --format png
if [ -f benchmarks/results/paper_case_pareto_tradeoff.png ]; then
    cp benchmarks/results/paper_case_pareto_tradeoff.png docs/figures/fig_tradeoff.png
fi
