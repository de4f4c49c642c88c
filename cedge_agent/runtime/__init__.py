"""Host tuning, not method: float types by hardware, thread counts, allocator settings."""
