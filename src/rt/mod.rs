//! Real-time runtime: scheduling, timing, statistics (filled in by the daemon issue).
