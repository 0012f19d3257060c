"""The worker runtime, in three modules: ``pool`` (bounded queue, admission, deadlines and the reply's
share of them, retries, the worker processes), ``worker`` (the worker process's loop and its thread
governor) and ``jobs`` (what crosses the pipe between them: the typed jobs and the pipe framing). The
front ends run requests on it only through ``service.pipeline.core``."""
