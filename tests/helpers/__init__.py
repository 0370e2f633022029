"""Test-only helpers (stores, stages, analytic scenes, a headless browser), imported as `helpers.<module>`."""
