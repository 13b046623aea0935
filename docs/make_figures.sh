#!/usr/bin/env bash
# Regenerate the README figures: the shipped paper case (configs/two_link.yaml), then `ilcrun report` into
# docs/figures (fig_*.png, the combined Fig. 1 (a)-(d), the GIF of the arm and index.md); the nine laws of
# configs/compare/ and their comparison report into docs/figures/compare; and the stiffness/recovery trade-off plot
# of the paper-case search.
# Re-runnable: the runs replace results/*.h5 (--force) and the reports overwrite their own files only.
# Use another ilcrun with ILCRUN=/path/to/ilcrun docs/make_figures.sh
set -euo pipefail
cd "$(dirname "$0")/.."
ILCRUN=${ILCRUN:-ilcrun}

"$ILCRUN" run configs/two_link.yaml -o results/two_link.h5 --force -q
"$ILCRUN" report results/two_link.h5 -o docs/figures --format png --combined --animate
files=()
for law in paper_law paper_law_model_loop arimoto feedback_only feedforward_only norm_optimal gradient model_free constrained; do
    # feedforward-only learning runs away and stops (exit 1: it leaves the safety envelope): its finished trials are kept
    "$ILCRUN" run "configs/compare/$law.yaml" -o "results/compare/$law.h5" --force -q || [ $? -eq 1 ]
    files+=("results/compare/$law.h5")
done
"$ILCRUN" report "${files[@]}" -o docs/figures/compare --format png
if [ -f benchmarks/results/paper_case_pareto_tradeoff.png ]; then
    cp benchmarks/results/paper_case_pareto_tradeoff.png docs/figures/fig_tradeoff.png
fi
