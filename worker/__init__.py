"""The job runner: claim, lease, heartbeat, retry, cancel; one handler per job kind."""
