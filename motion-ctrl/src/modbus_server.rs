//! The Modbus TCP server: a tokio-modbus `Service` mapping FC03/04/06/16/23 onto the register map.

use std::future::{ready, Ready};
use std::net::SocketAddr;
use std::sync::Arc;

use proto::modbus::{setpoint, CommandWord, MapError};
use tokio::net::TcpListener;
use tokio::sync::{broadcast, OwnedSemaphorePermit, Semaphore};
use tokio_modbus::server::tcp::{accept_tcp_connection, Server};
use tokio_modbus::{ExceptionCode, Request, Response};

use crate::process_image::{lock, Counters, ProcessImage};
use crate::register_map::RegisterMap;

/// Most Modbus connections served at once; more are refused until one closes.
pub const MAX_CONNECTIONS: usize = 16;

/// One connection's view of the register map.
pub struct MapService {
    /// The shared register map and counters.
    image: Arc<ProcessImage>,
    /// Who is connected, for logs.
    peer: SocketAddr,
    /// This connection's id in the image's command block.
    id: u64,
    /// Held while the connection lives, so the connection cap frees up on close.
    _permit: OwnedSemaphorePermit,
}

fn exception(e: MapError) -> ExceptionCode {
    match e {
        MapError::IllegalAddress => ExceptionCode::IllegalDataAddress,
        MapError::IllegalValue => ExceptionCode::IllegalDataValue,
    }
}

/// Whether a request writes the sequence register, which the master writes once per master cycle.
fn writes_sequence(req: &Request<'_>) -> bool {
    let covers = |start: u16, len: usize| {
        let seq = usize::from(setpoint::SEQUENCE);
        usize::from(start) <= seq && seq < usize::from(start) + len
    };
    match req {
        Request::WriteSingleRegister(a, _) => covers(*a, 1),
        Request::WriteMultipleRegisters(a, vs) => covers(*a, vs.len()),
        Request::ReadWriteMultipleRegisters(_, _, a, vs) => covers(*a, vs.len()),
        _ => false,
    }
}

impl Drop for MapService {
    fn drop(&mut self) {
        // The connection closed: a writer that leaves frees the block at once.
        lock(&self.image.command_block).release(self.id);
    }
}

/// What a write request would be refused for, checked before the writer's
/// claim so that a bad request gets 02/03 whoever holds the block; `None` for reads.
fn write_check(map: &RegisterMap, req: &Request<'_>) -> Option<Result<(), MapError>> {
    match req {
        Request::WriteSingleRegister(a, v) => Some(map.check_write_request(*a, &[*v])),
        Request::WriteMultipleRegisters(a, vs) => Some(map.check_write_request(*a, vs)),
        Request::ReadWriteMultipleRegisters(ra, rn, wa, vs) => {
            Some(map.check_read_write_request(*ra, *rn, *wa, vs))
        }
        _ => None,
    }
}

impl MapService {
    fn answer(&self, req: Request<'static>) -> Result<Response, ExceptionCode> {
        let mut map = lock(&self.image.registers);
        let now = std::time::Instant::now();
        lock(&self.image.command_block).seen(self.id, now);
        if let Some(check) = write_check(&map, &req) {
            if let Err(e) = check {
                drop(map);
                tracing::warn!(peer = %self.peer, request = ?req, "refused a modbus request: {e}");
                return Err(exception(e));
            }
            if let Err(busy) = lock(&self.image.command_block).claim(self.id, now) {
                drop(map);
                Counters::bump(&self.image.counters.modbus_busy);
                tracing::warn!(
                    peer = %self.peer,
                    holder = busy.holder,
                    "refused a modbus write with exception 06 (server device busy): another connection holds the setpoint block; it frees when that client disconnects or sends nothing for 1 s"
                );
                return Err(ExceptionCode::ServerDeviceBusy);
            }
        }
        let quick_stop_before = map.setpoints().command.has(CommandWord::QUICK_STOP);
        let r = match &req {
            Request::ReadHoldingRegisters(a, n) => {
                map.read_holding(*a, *n).map(Response::ReadHoldingRegisters)
            }
            Request::ReadInputRegisters(a, n) => {
                map.read_input(*a, *n).map(Response::ReadInputRegisters)
            }
            Request::WriteSingleRegister(a, v) => map
                .write(*a, &[*v])
                .map(|()| Response::WriteSingleRegister(*a, *v)),
            Request::WriteMultipleRegisters(a, vs) => map
                .write(*a, vs)
                .map(|()| Response::WriteMultipleRegisters(*a, vs.len() as u16)),
            Request::ReadWriteMultipleRegisters(ra, rn, wa, vs) => map
                .read_write(*ra, *rn, *wa, vs)
                .map(Response::ReadWriteMultipleRegisters),
            _ => {
                drop(map);
                tracing::warn!(peer = %self.peer, request = ?req, "refused a modbus request: function not supported (use 3, 4, 6, 16 or 23)");
                return Err(ExceptionCode::IllegalFunction);
            }
        };
        if r.is_ok() && writes_sequence(&req) {
            // Stamped under the map's lock, so the cycle reads a setpoint and its time together.
            let sequence = map.setpoints().sequence;
            self.image
                .stamp_setpoints(sequence, std::time::Instant::now());
        }
        if r.is_ok() && !quick_stop_before && map.setpoints().command.has(CommandWord::QUICK_STOP) {
            self.image.quick_stop_now();
        }
        drop(map);
        r.map_err(|e| {
            tracing::warn!(peer = %self.peer, request = ?req, "refused a modbus request: {e}");
            exception(e)
        })
    }
}

impl tokio_modbus::server::Service for MapService {
    type Request = Request<'static>;
    type Response = Response;
    type Exception = ExceptionCode;
    type Future = Ready<Result<Response, ExceptionCode>>;

    fn call(&self, req: Self::Request) -> Self::Future {
        Counters::bump(&self.image.counters.modbus_requests);
        let r = self.answer(req);
        if r.is_err() {
            Counters::bump(&self.image.counters.modbus_exceptions);
        }
        ready(r)
    }
}

/// Serves Modbus on `listener` until shutdown; open connections are dropped then.
pub async fn run(
    listener: TcpListener,
    image: Arc<ProcessImage>,
    mut shutdown: broadcast::Receiver<()>,
) -> std::io::Result<()> {
    let limit = Arc::new(Semaphore::new(MAX_CONNECTIONS));
    let new_service = {
        let image = image.clone();
        move |peer: SocketAddr| {
            let Ok(permit) = limit.clone().try_acquire_owned() else {
                tracing::warn!(%peer, "refused a modbus connection: {MAX_CONNECTIONS} are open already");
                return Ok(None);
            };
            Counters::bump(&image.counters.modbus_connections);
            tracing::info!(%peer, "modbus client connected");
            let id = image
                .next_connection
                .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            Ok(Some(MapService {
                image: image.clone(),
                peer,
                id,
                _permit: permit,
            }))
        }
    };
    let on_connected = |stream, peer| {
        let r = accept_tcp_connection(stream, peer, &new_service);
        async move { r }
    };
    let on_error = |e: std::io::Error| tracing::debug!("modbus connection ended: {e}");
    let stop = async move {
        let _ = shutdown.recv().await;
    };
    Server::new(listener)
        .serve_until(&on_connected, on_error, stop)
        .await
        .map(|_| ())
}
