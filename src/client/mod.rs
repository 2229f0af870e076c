//! Clients of the server: the `/v1/stream` client shared by `surgscene stream` and the
//! `serve --demo` source, the frame-folder reader and the latency summary they print.

pub mod demo;
pub mod frames;
pub mod stream;
pub mod summary;
