//! Client library of the freepush MPC service (`freepush.v1.FreePush`),
//! and the `freepush` command line built on it. No solver is linked: the
//! embedded plant uses the model crate only.
//!
//! ```no_run
//! # async fn demo() -> freepush_client::Result<()> {
//! use freepush_client::{config, connect, ConnectOptions, Plant};
//! let client = connect("127.0.0.1:50051", ConnectOptions::default()).await?;
//! let cfg = config::ConfigBuilder::new().mpc(|m| m.horizon(30)).build();
//! let model = config::model(&cfg);
//! let mut plant = Plant::at_origin(model, config::dt(&cfg));
//! let goal = freepush_client::plant::relative_goal(&model, &plant.state, 1.0, 0.0);
//! let mut session = client
//!     .session(config::SessionConfigBuilder::new(goal.x, goal.y).config(cfg).build())
//!     .await?;
//! let reply = session.step(plant.observation(0)).await?;
//! plant.step(reply.v, reply.omega);
//! # Ok(()) }
//! ```
//!
//! Modules:
//! - [`client`]: [`connect`], [`ConnectOptions`], [`Client`] (plan, simulate, stats, health);
//! - [`session`]: [`Session`], one control stream, with reconnects;
//! - [`config`]: builders for the configuration messages, the JSON form;
//! - [`plant`]: the embedded plant and its observations;
//! - [`closed_loop`]: a lock-step push through a session;
//! - [`load`]: the real-time multi-robot load generator;
//! - [`latency`]: percentile summaries;
//! - [`svg`]: the picture of a push;
//! - [`json`]: JSON renderings of replies;
//! - [`local_server`]: running a `freepush-server` child process;
//! - [`error`]: the [`Error`] type.

pub mod client;
pub mod closed_loop;
pub mod config;
pub mod error;
pub mod json;
pub mod latency;
pub mod load;
pub mod local_server;
pub mod plant;
pub mod session;
pub mod svg;

pub use client::{connect, normalize_address, Client, ConnectOptions, DEFAULT_ADDRESS};
pub use error::{Error, Result};
pub use freepush_proto::v1 as pb;
pub use plant::Plant;
pub use session::{Session, SessionReceiver, SessionSender};
pub use tonic_health::pb::health_check_response::ServingStatus;
