//! freepush server library.
