"""Shared test settings: no telemetry, headless plotting."""

import os

os.environ.setdefault("DVC_NO_ANALYTICS", "1")
os.environ.setdefault("RERUN_ANALYTICS", "0")
os.environ.setdefault("MPLBACKEND", "Agg")
os.environ.setdefault("CI", "true")
