"""Jobs: what a command does once its options are parsed (plan, execute through the engine,
analyse, store, report), as plain functions returning data. Commands call jobs and never each
other; the campaign calls the same jobs as the single commands."""
