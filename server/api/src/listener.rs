//! Limits on every listener, so that slow or idle clients cannot hold the
//! server (slowloris): a cap on open connections per listener, and a
//! deadline for a request's headers (HTTP/1) and body (HTTP).
//!
//! A connection past the cap is closed as soon as it is accepted, before
//! any TLS handshake or read, and counted in
//! `adawam_connections_refused_total{listener}`. The permit a connection
//! holds is released when it closes.

use std::io;
use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll};
use std::time::Duration;

use axum_server::accept::Accept;
use futures::future::BoxFuture;
use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::TcpStream;
use tokio::sync::{OwnedSemaphorePermit, Semaphore};

use adawam_engine::metrics as m;

/// The limits of one listener.
#[derive(Debug, Clone, Copy)]
pub struct ListenerLimits {
    /// Most connections open at once.
    pub max_connections: usize,
    /// Longest a client may take to send a request's headers (HTTP/1).
    pub header_read_timeout: Duration,
    /// Longest a client may take to send a request's body (HTTP).
    pub body_read_timeout: Duration,
}

/// An acceptor that admits at most `max_connections` open connections,
/// then runs `inner` (TCP_NODELAY, TLS) on the admitted ones.
#[derive(Debug, Clone)]
pub struct ConnectionLimit<A> {
    inner: A,
    permits: Arc<Semaphore>,
    listener: &'static str,
}

impl<A> ConnectionLimit<A> {
    /// `inner` behind a cap of `max` connections; `listener` names it in the metric.
    pub fn new(inner: A, max: usize, listener: &'static str) -> Self {
        ConnectionLimit {
            inner,
            permits: Arc::new(Semaphore::new(max.max(1))),
            listener,
        }
    }

    /// A permit for one more connection, or `None` (counted) at the cap.
    fn admit(&self) -> Option<OwnedSemaphorePermit> {
        let permit = Arc::clone(&self.permits).try_acquire_owned().ok();
        if permit.is_none() {
            metrics::counter!(m::CONNECTIONS_REFUSED, "listener" => self.listener).increment(1);
        }
        permit
    }
}

impl<S, A> Accept<TcpStream, S> for ConnectionLimit<A>
where
    A: Accept<TcpStream, S>,
    A::Future: Send + 'static,
    A::Stream: Send + 'static,
    A::Service: Send + 'static,
{
    type Stream = Counted<A::Stream>;
    type Service = A::Service;
    type Future = BoxFuture<'static, io::Result<(Self::Stream, Self::Service)>>;

    fn accept(&self, stream: TcpStream, service: S) -> Self::Future {
        let Some(permit) = self.admit() else {
            drop(stream);
            return Box::pin(async {
                Err(io::Error::other(
                    "the listener's connection limit is reached",
                ))
            });
        };
        let accepting = self.inner.accept(stream, service);
        Box::pin(async move {
            let (inner, service) = accepting.await?;
            Ok((
                Counted {
                    inner,
                    _permit: permit,
                },
                service,
            ))
        })
    }
}

/// A connection that holds its listener's permit until it closes.
#[derive(Debug)]
pub struct Counted<S> {
    inner: S,
    _permit: OwnedSemaphorePermit,
}

impl<S: AsyncRead + Unpin> AsyncRead for Counted<S> {
    fn poll_read(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<io::Result<()>> {
        Pin::new(&mut self.inner).poll_read(cx, buf)
    }
}

impl<S: AsyncWrite + Unpin> AsyncWrite for Counted<S> {
    fn poll_write(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.inner).poll_write(cx, buf)
    }

    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.inner).poll_flush(cx)
    }

    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.inner).poll_shutdown(cx)
    }

    fn poll_write_vectored(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[io::IoSlice<'_>],
    ) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.inner).poll_write_vectored(cx, bufs)
    }

    fn is_write_vectored(&self) -> bool {
        self.inner.is_write_vectored()
    }
}

impl<S: tonic::transport::server::Connected> tonic::transport::server::Connected for Counted<S> {
    type ConnectInfo = S::ConnectInfo;

    fn connect_info(&self) -> Self::ConnectInfo {
        self.inner.connect_info()
    }
}

/// The gRPC listener's connections, TCP_NODELAY set, at most
/// `max_connections` open at once (the others are closed at once).
pub fn grpc_incoming(
    listener: tokio::net::TcpListener,
    max_connections: usize,
) -> impl futures::Stream<Item = io::Result<Counted<TcpStream>>> {
    let limit = ConnectionLimit::new((), max_connections, "grpc");
    futures::stream::unfold((listener, limit), |(listener, limit)| async move {
        loop {
            let conn = match listener.accept().await {
                Ok((tcp, _)) => tcp,
                Err(e) => return Some((Err(e), (listener, limit))),
            };
            let Some(permit) = limit.admit() else {
                continue; // dropped: closed at once
            };
            let _ = conn.set_nodelay(true);
            let counted = Counted {
                inner: conn,
                _permit: permit,
            };
            return Some((Ok(counted), (listener, limit)));
        }
    })
}
