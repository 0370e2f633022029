"""The framework's machinery, floor by floor (each sub-package imports only those before it):
io (the store's bytes) -> state (task state) -> ownership -> store -> plan -> run -> cli.
It names no stage: what it needs of one is a hook on framework.Stage (docs/architecture.md)."""
