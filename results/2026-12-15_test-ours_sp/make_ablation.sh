#!/usr/bin/env bash
# Re-creates ablation.md from the saved records (run from the repository root).
S=results/2026-12-15_test-ours_sp; R=results/2026-12-15_test-ours/records
python tools/ablation_table.py FOP-125=$R/fop-125.jsonl FOP-1000=$R/fop-1000.jsonl FISS+-1000=$R/fiss-1000.jsonl \
  "SP-64 full (width 1.0)"=$S/full/sp-64.slim.jsonl "SP-64 full (width 0.25)"=$S/w25/sp-64.slim.jsonl \
  "SP-64 no gen. MSE (0.25)"=$S/no_gen/sp-64.slim.jsonl "SP-64 std. normal prior (0.25)"=$S/std_prior/sp-64.slim.jsonl \
  "SP-64 ego state (0.25, the default checkpoint)"=$S/ego/sp-64.slim.jsonl \
  "SP-64 previous default (CPU-trained, 50 scenarios, paper-cost expert)"=$S/cpu_old/sp-64.slim.jsonl \
  "SP-64 ego state + warm start (ours, the default)"=$S/ego_warm/sp-64.slim.jsonl
