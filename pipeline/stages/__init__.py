"""Stage kinds: one module per kind, each with a `Params` dataclass and `run(ctx, p)`."""
