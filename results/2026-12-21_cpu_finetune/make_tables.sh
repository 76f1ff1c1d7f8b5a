#!/usr/bin/env bash
# Re-creates the README's 2026-12-21 SP table from the saved records (run from the repository root).
S=results/2026-12-15_test-ours_sp; R=results/2026-12-15_test-ours/records; F=results/2026-12-21_cpu_finetune/closed_loop
python tools/ablation_table.py FOP-1000=$R/fop-1000.jsonl \
  "SP-64 default (ego, 565 scenarios), no warm start"=$S/ego/sp-64.slim.jsonl \
  "SP-64 fine-tuned, no warm start"=$F/ft_nowarm/sp-64.slim.jsonl \
  "SP-64 default + warm start"=$S/ego_warm/sp-64.slim.jsonl \
  "SP-64 fine-tuned + warm start"=$F/ft/sp-64.slim.jsonl
# the default checkpoint re-run at this commit (same outcomes in 190 of 190 scenarios as the 12-15 run)
python tools/ablation_table.py "SP-64 default + warm start (12-15 run)"=$S/ego_warm/sp-64.slim.jsonl \
  "SP-64 default + warm start (rerun 12-21)"=$F/default_rerun/sp-64.slim.jsonl
python tools/ablation_table.py "SP-64 default, no warm start (12-15 run)"=$S/ego/sp-64.slim.jsonl \
  "SP-64 default, no warm start (rerun 12-21)"=$F/default_nowarm_rerun/sp-64.slim.jsonl
