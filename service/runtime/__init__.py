"""The worker runtime: the pool (bounded queue, admission, deadlines, retries, worker processes), the
worker process's loop, the pipe framing between them, the typed jobs they run, the reply budget and the
thread governor. The front ends reach it only through ``service.core``."""
