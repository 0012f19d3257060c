"""Prometheus metrics of one server instance (its own registry, so tests can run several).

Names (all prefixed ``rice_``):
requests_total{api,route,status}, request_latency_seconds{api,route},
queue_wait_seconds, inference_seconds, queue_depth, queue_capacity,
workers{state}, workers_busy, workers_ready, worker_restarts_total{reason},
worker_stalls_total{reason}, worker_rss_bytes{slot}, retries_total,
cancelled_total, rejected_total{reason}, partial_results_total,
tree_nodes, tree_edges, tree_graphs (histograms), objects_out (histogram);
plus the API process's ``process_*`` (resident memory, CPU, open fds).
"""

from __future__ import annotations

from typing import Any, Callable, Iterable

from prometheus_client import CollectorRegistry, Counter, Histogram, ProcessCollector, disable_created_metrics
from prometheus_client.core import GaugeMetricFamily

LATENCY_BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 20, 40, 80)
SIZE_BUCKETS = (1, 5, 10, 25, 50, 100, 200, 350, 500, 1000, 2000, 5000, 10000)


class PoolCollector:
    """The pool's gauges, read from its snapshot at scrape time.

    The pool registers one with the metrics' registry (``metrics.registry.register(PoolCollector(
    pool.snapshot))``); this module knows the snapshot's keys, not the pool.
    """

    def __init__(self, snapshot: Callable[[], dict[str, Any]]):
        self.snapshot = snapshot

    def collect(self) -> Iterable[GaugeMetricFamily]:
        snap = self.snapshot()
        g = GaugeMetricFamily("rice_queue_depth", "requests waiting for a worker")
        g.add_metric([], snap["queue_depth"])
        yield g
        g = GaugeMetricFamily("rice_queue_capacity", "requests allowed to wait (queue_size)")
        g.add_metric([], snap["queue_size"])
        yield g
        g = GaugeMetricFamily("rice_workers_busy", "workers refining a request now")
        g.add_metric([], snap["busy_workers"])
        yield g
        g = GaugeMetricFamily("rice_workers_ready", "workers loaded and healthy (idle or busy)")
        g.add_metric([], snap["ready_workers"])
        yield g
        g = GaugeMetricFamily("rice_workers", "worker slots by state", labels=["state"])
        counts: dict[str, int] = {}
        for w in snap["workers"]:
            counts[w["state"]] = counts.get(w["state"], 0) + 1
        for state in ("starting", "ready", "busy", "stalled", "restarting", "stopping", "dead"):
            g.add_metric([state], counts.get(state, 0))
        yield g
        g = GaugeMetricFamily("rice_worker_rss_bytes", "resident memory of each worker", labels=["slot"])
        for w in snap["workers"]:
            g.add_metric([str(w["slot"])], w["rss_bytes"])
        yield g
        g = GaugeMetricFamily("rice_ready", "1 when /readyz would answer 200")
        g.add_metric([], 1 if snap["ready"] else 0)
        yield g


class ServiceMetrics:
    def __init__(self) -> None:
        disable_created_metrics()  # no *_created series: they double the output and nobody graphs them
        r = self.registry = CollectorRegistry()  # the pool adds its gauges as a PoolCollector
        self.requests = Counter("rice_requests_total", "requests answered, by API, route and status",
                                ["api", "route", "status"], registry=r)
        self.latency = Histogram("rice_request_latency_seconds", "request latency from arrival to answer",
                                 ["api", "route"], buckets=LATENCY_BUCKETS, registry=r)
        self.queue_wait = Histogram("rice_queue_wait_seconds", "time accepted requests waited for a worker",
                                    buckets=LATENCY_BUCKETS, registry=r)
        self.inference = Histogram("rice_inference_seconds", "time a worker spent on one request (refine or score)",
                                   buckets=LATENCY_BUCKETS, registry=r)
        self.worker_restarts = Counter("rice_worker_restarts_total", "worker processes started to replace one",
                                       ["reason"], registry=r)
        self.worker_stalls = Counter("rice_worker_stalls_total", "workers declared stalled and killed",
                                     ["reason"], registry=r)
        self.retries = Counter("rice_retries_total", "requests re-run after their worker died", registry=r)
        self.cancelled = Counter("rice_cancelled_total", "requests whose client went away", registry=r)
        self.rejected = Counter("rice_rejected_total", "requests refused or failed, by reason", ["reason"],
                                registry=r)
        self.partial = Counter("rice_partial_results_total", "results cut short by their deadline", registry=r)
        self.tree_nodes = Histogram("rice_tree_nodes", "graph nodes in the sample tree per request",
                                    buckets=SIZE_BUCKETS, registry=r)
        self.tree_edges = Histogram("rice_tree_edges", "graph edges in the sample tree per request",
                                    buckets=SIZE_BUCKETS, registry=r)
        self.tree_graphs = Histogram("rice_tree_graphs", "graphs in the sample tree per request",
                                     buckets=SIZE_BUCKETS, registry=r)
        self.objects_out = Histogram("rice_objects_out", "objects in the refined segmentation",
                                     buckets=SIZE_BUCKETS, registry=r)
        ProcessCollector(registry=r)  # the API process's own process_resident_memory_bytes, cpu, fds

    def observe_request(self, api: str, route: str, status: str, seconds: float) -> None:
        """One answered request of either front end (``api``: rest | grpc)."""
        self.requests.labels(api, route, status).inc()
        self.latency.labels(api, route).observe(seconds)

    def observe_result(self, result) -> None:
        """Record the tree size and partial flag of a RefineResult."""
        self.tree_nodes.observe(result.stats.nodes)
        self.tree_edges.observe(result.stats.edges)
        self.tree_graphs.observe(result.stats.graphs)
        self.objects_out.observe(len(result.objects))
        if result.partial:
            self.partial.inc()
