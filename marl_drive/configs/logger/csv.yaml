defaults:
  - logger_schema
wandb: false
csv: true
progress_bar: false
