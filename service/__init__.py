"""The RICE refinement microservice (REST + gRPC in front of a worker pool)."""
