"""Layout geometry derived from the stored boundaries (pure numpy, no stage)."""
