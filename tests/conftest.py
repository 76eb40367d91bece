"""Shared test settings: no telemetry, headless plotting."""

import os

os.environ.setdefault("DVC_NO_ANALYTICS", "1")
os.environ.setdefault("RERUN_ANALYTICS", "0")
os.environ.setdefault("MPLBACKEND", "Agg")
os.environ.setdefault("CI", "true")
# A local Ray's raylet waits 15 s for its dashboard agent by default: too short on a loaded
# 2-core machine (it then aborts); the tests give it more.
os.environ.setdefault("RAY_agent_register_timeout_ms", "120000")
