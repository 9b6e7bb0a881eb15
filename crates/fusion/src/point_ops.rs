//! (owned by the recovery engineer; being written)
