"""Self-improvement: robot adaptation, the loop, methods, advantages (import-free package)."""
