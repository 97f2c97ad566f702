"""How a process runs: threads and device (:mod:`~.device`), the memory allocator, interrupts,
progress lines and the training loop's stage clock."""
