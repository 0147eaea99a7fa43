"""Small synthetic recordings with known geometry, made in code, for tests, benchmarks and the demo."""
