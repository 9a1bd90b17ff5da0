# wandb offline (no account, no network) + CSV, both under run_dir
defaults:
  - logger_schema
wandb: true
csv: true
