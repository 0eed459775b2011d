//! Client library of the freepush MPC service (`freepush.v1.FreePush`),
//! and the `freepush` command line built on it. No solver is linked: the
//! plants come from `freepush-plant`, the settings from `freepush-config`.
//!
//! ```no_run
//! # async fn demo() -> freepush_client::Result<()> {
//! use freepush_client::{config, connect, ConnectOptions};
//! use freepush_plant::{Plant, PlantKind, PlantSettings};
//! let client = connect("127.0.0.1:50051", ConnectOptions::default()).await?;
//! let cfg = config::ConfigBuilder::new().mpc(|m| m.horizon(30)).build();
//! let c = config::effective(&cfg)?;
//! let start = [0.0; freepush_model::NX];
//! let mut plant = PlantSettings::nominal(PlantKind::Physics)
//!     .build(&c.robot, &c.object, &start, c.mpc.dt)?;
//! let g = freepush_plant::relative_goal(&c.model(), &start, 1.0, 0.0);
//! let mut session = client
//!     .session(config::SessionConfigBuilder::new(g[0], g[1]).config(cfg).build())
//!     .await?;
//! let observation = freepush_config::convert::observation_msg(0, &plant.observe());
//! let reply = session.step(observation).await?;
//! plant.step(reply.v, reply.omega);
//! # Ok(()) }
//! ```
//!
//! Modules:
//! - [`client`]: [`connect`], [`ConnectOptions`], [`Client`] (plan, simulate, stats, health);
//! - [`session`]: [`Session`], one control stream, with reconnects;
//! - [`config`]: builders for the configuration messages;
//! - [`closed_loop`]: a lock-step push through a session;
//! - [`load`]: the real-time multi-robot load generator;
//! - [`svg`]: the picture of a push;
//! - [`json`]: JSON renderings of replies;
//! - [`local_server`]: running a `freepush-server` child process;
//! - [`error`]: the [`Error`] type.

pub mod client;
pub mod closed_loop;
pub mod config;
pub mod error;
pub mod json;
pub mod load;
pub mod local_server;
pub mod session;
pub mod svg;

pub use client::{
    connect, normalize_address, AuthorizedChannel, Client, ConnectOptions, TlsOptions, Token,
    DEFAULT_ADDRESS,
};
pub use error::{Error, Result};
pub use freepush_proto::v1 as pb;
pub use session::{Session, SessionReceiver, SessionSender};
pub use tonic_health::pb::health_check_response::ServingStatus;
