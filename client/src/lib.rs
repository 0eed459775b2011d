//! freepush client library.
