"""Test settings: Hypothesis example counts come from HAPG_HYPOTHESIS_EXAMPLES (default 60)."""

import os

from hypothesis import HealthCheck, settings

settings.register_profile(
    "hapg",
    max_examples=int(os.environ.get("HAPG_HYPOTHESIS_EXAMPLES", "60")),
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
    derandomize=os.environ.get("CI") == "true",
)
settings.load_profile("hapg")
