//! The Prometheus endpoint (`--metrics-listen`), on axum: `GET /metrics`
//! (and HEAD) answers the text exposition, any other path 404. Every
//! response closes its connection, one scrape per connection.

use std::future::Future;

use axum::extract::State;
use axum::http::{header, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::serve::Listener;
use axum::Router;

/// The content type of the Prometheus text format.
const PROMETHEUS_TEXT: &str = "text/plain; version=0.0.4; charset=utf-8";

/// The text exposition, made afresh for each scrape.
pub(super) trait Render: Fn() -> String + Clone + Send + Sync + 'static {}
impl<F: Fn() -> String + Clone + Send + Sync + 'static> Render for F {}

/// Serves `render()` on `GET /metrics` until `stop` resolves, then lets the
/// scrapes under way finish. `listener` is a TCP one, or TLS
/// ([`super::tls::Listener`]).
pub(super) async fn serve<L>(
    listener: L,
    render: impl Render,
    stop: impl Future<Output = ()> + Send + 'static,
) -> std::io::Result<()>
where
    L: Listener,
    L::Addr: std::fmt::Debug,
{
    axum::serve(listener, router(render))
        .with_graceful_shutdown(stop)
        .await
}

fn router<R: Render>(render: R) -> Router {
    Router::<R>::new()
        .route("/metrics", get(metrics::<R>))
        .with_state(render)
        .fallback(not_found)
        .layer(axum::middleware::map_response(close_connection))
}

async fn metrics<R: Render>(State(render): State<R>) -> impl IntoResponse {
    ([(header::CONTENT_TYPE, PROMETHEUS_TEXT)], render())
}

async fn not_found() -> impl IntoResponse {
    (StatusCode::NOT_FOUND, "not found: try /metrics\n")
}

async fn close_connection(mut response: Response) -> Response {
    response
        .headers_mut()
        .insert(header::CONNECTION, HeaderValue::from_static("close"));
    response
}

#[cfg(test)]
mod tests {
    use std::net::SocketAddr;
    use std::time::Duration;

    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    use tokio::net::{TcpListener, TcpStream};

    /// Sends `request` and reads the answer to the end of the connection.
    async fn ask(addr: SocketAddr, request: &str) -> String {
        let mut c = TcpStream::connect(addr).await.unwrap();
        c.write_all(request.as_bytes()).await.unwrap();
        let mut answer = String::new();
        tokio::time::timeout(Duration::from_secs(5), c.read_to_string(&mut answer))
            .await
            .expect("the connection was not closed after the response")
            .unwrap();
        answer
    }

    #[tokio::test]
    async fn serves_metrics_404s_the_rest_and_stops() {
        let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap();
        let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
        let server = tokio::spawn(super::serve(
            listener,
            || "freepush_up 1\n".to_string(),
            async {
                let _ = stop_rx.await;
            },
        ));

        let ok = ask(addr, "GET /metrics HTTP/1.1\r\nHost: x\r\n\r\n").await;
        assert!(ok.starts_with("HTTP/1.1 200 OK\r\n"), "{ok}");
        let lower = ok.to_ascii_lowercase();
        assert!(
            lower.contains("\r\ncontent-type: text/plain; version=0.0.4; charset=utf-8\r\n"),
            "{ok}"
        );
        assert!(lower.contains("\r\nconnection: close\r\n"), "{ok}");
        assert!(ok.ends_with("\r\n\r\nfreepush_up 1\n"), "{ok}");

        // No Host header, a query string: still the metrics.
        let ok = ask(addr, "GET /metrics?x=1 HTTP/1.1\r\n\r\n").await;
        assert!(ok.starts_with("HTTP/1.1 200 OK\r\n"), "{ok}");

        let head = ask(addr, "HEAD /metrics HTTP/1.1\r\n\r\n").await;
        assert!(head.starts_with("HTTP/1.1 200 OK\r\n"), "{head}");
        assert!(
            head.ends_with("\r\n\r\n"),
            "a HEAD answer has no body: {head}"
        );

        let missing = ask(addr, "GET /other HTTP/1.1\r\n\r\n").await;
        assert!(
            missing.starts_with("HTTP/1.1 404 Not Found\r\n"),
            "{missing}"
        );
        assert!(
            missing
                .to_ascii_lowercase()
                .contains("\r\nconnection: close\r\n"),
            "{missing}"
        );

        stop_tx.send(()).unwrap();
        tokio::time::timeout(Duration::from_secs(5), server)
            .await
            .expect("the endpoint did not stop")
            .unwrap()
            .unwrap();
        assert!(TcpStream::connect(addr).await.is_err());
    }
}
