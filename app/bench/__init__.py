"""Benchmarks: `python -m app bench NAME`, one JSON object on stdout. Each module has main(argv, config_path)."""
