//! Helpers for the system tests that start the real processes.
