//! (owned by the matching/semantic engineer; being written)
