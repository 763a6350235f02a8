"""Prometheus metrics of the service: jobs by status, queue length and view times read from the
job store at scrape time (so every API replica reports the same numbers, whichever worker ran
the jobs), and the latency of this process's HTTP requests.

``nr2_jobs`` counts the jobs of the caller's key only (a key never learns how many jobs other keys
have); with ``NR2_PUBLIC_METRICS`` (an anonymous scraper the operator allowed) it counts every job."""

from __future__ import annotations

from collections.abc import Callable, Iterator

from prometheus_client import CollectorRegistry, Histogram, generate_latest
from prometheus_client.core import GaugeMetricFamily, HistogramMetricFamily, Metric
from prometheus_client.registry import Collector

from service.context import Services

VIEW_SECONDS_BUCKETS = (0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 20.0, 40.0, 80.0, 160.0, 320.0)
HTTP_BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0)


class _StoreCollector(Collector):
    def __init__(self, services: Callable[[], Services], owner: str | None) -> None:
        self.services = services
        self.owner = owner

    def collect(self) -> Iterator[Metric]:
        services = self.services()
        jobs = GaugeMetricFamily(
            "nr2_jobs", "Jobs by status (the caller's, or all for a public scrape).", labels=["status"]
        )
        for status, count in sorted(services.store.counts_by_status(self.owner).items()):
            jobs.add_metric([status], count)
        yield jobs
        length = services.queue.length()
        queue = GaugeMetricFamily("nr2_queue_length", "Jobs waiting in the queue for a worker (-1: unknown).")
        queue.add_metric([], -1 if length is None else length)
        yield queue
        cumulative, total, count = services.store.view_seconds_histogram(VIEW_SECONDS_BUCKETS)
        views = HistogramMetricFamily("nr2_view_seconds", "Measured time of one view's depth map, seconds.")
        buckets = [(str(b), c) for b, c in zip(VIEW_SECONDS_BUCKETS, cumulative, strict=True)]
        views.add_metric([], buckets + [("+Inf", count)], sum_value=total)
        yield views


class ServiceMetrics:
    """One registry per app (tests build many apps in one process)."""

    def __init__(self, services: Callable[[], Services]) -> None:
        self.services = services
        self.registry = CollectorRegistry()
        self.http_seconds = Histogram(
            "nr2_http_request_duration_seconds",
            "Latency of HTTP requests by method, route template and status.",
            ["method", "route", "status"],
            buckets=HTTP_BUCKETS,
            registry=self.registry,
        )

    def render(self, owner: str | None = None) -> bytes:
        """The metrics text; job counts of ``owner`` alone (None: every owner)."""
        store = CollectorRegistry()
        store.register(_StoreCollector(self.services, owner))
        return generate_latest(store) + generate_latest(self.registry)
