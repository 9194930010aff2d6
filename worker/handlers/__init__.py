"""One module per job kind; each exposes `run(ctx) -> result dict` and calls e4p."""
