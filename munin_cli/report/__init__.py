"""Reports: tables, figures and markdown built from model evaluations and run logs."""
