"""Read-only observers of a running session: status client, MCAP recording and replay, the dashboard."""
