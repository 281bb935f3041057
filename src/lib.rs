//! Workspace root: integration tests live in `tests/`.
