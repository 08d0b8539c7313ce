"""The project's own SUMO scenarios, generated from its own node/edge/route descriptions."""

from sim_bridge.scenarios.intersection import (
    IntersectionConfig,
    ScenarioFiles,
    build_intersection,
    default_cache_dir,
)

__all__ = ["IntersectionConfig", "ScenarioFiles", "build_intersection", "default_cache_dir"]
