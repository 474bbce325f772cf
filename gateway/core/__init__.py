"""The gateway's pure core: time sync, clustering, registry and the pipeline that joins them.

No I/O, no clocks, deterministic: every input carries its time (docs/architecture.md, L2).
"""

from gateway.core.clustering import ClusterConfig, Clusterer
from gateway.core.events import Event, View, ViewGroup
from gateway.core.pipeline import Pipeline, PipelineConfig, group_record
from gateway.core.registry import Registry
from gateway.core.timesync import ClockModel, TimeSync, TimesyncConfig

__all__ = [
    "ClockModel",
    "ClusterConfig",
    "Clusterer",
    "Event",
    "Pipeline",
    "PipelineConfig",
    "Registry",
    "TimeSync",
    "TimesyncConfig",
    "View",
    "ViewGroup",
    "group_record",
]
