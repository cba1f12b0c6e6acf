"""Frontend: patch sampling, patch flow and the DPVO-style patch graph."""
