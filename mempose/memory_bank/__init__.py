"""NumPy category memory for the CPU runtime: same rules as the torch ``CategoryMemory``, no torch."""

from mempose.memory_bank.bank import (
    FORMAT_VERSION,
    GUMBEL_EPS,
    MEMORY_MODES,
    MEMORY_STRATEGIES,
    MemoryBank,
    MemoryBankError,
    bank_checksum,
    choose_update_slot,
    cosine_to_rows,
    gumbel_from_uniform,
)

__all__ = [
    "FORMAT_VERSION",
    "GUMBEL_EPS",
    "MEMORY_MODES",
    "MEMORY_STRATEGIES",
    "MemoryBank",
    "MemoryBankError",
    "bank_checksum",
    "choose_update_slot",
    "cosine_to_rows",
    "gumbel_from_uniform",
]
