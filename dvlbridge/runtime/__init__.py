"""The bridge's concurrency: the task wiring, worker threads and the systemd protocol."""
