//! The virtual bus delivers every frame to every node, its own included, and drops malformed datagrams.

use std::net::{Ipv4Addr, SocketAddrV4};
use std::time::Duration;

use canbus::{Bus, BusSpec};
use proto::canopen::CanFrame;

fn private_bus(port: u16) -> BusSpec {
    BusSpec::Multicast(SocketAddrV4::new(Ipv4Addr::new(239, 255, 74, 9), port))
}

async fn next(bus: &Bus) -> CanFrame {
    tokio::time::timeout(Duration::from_secs(2), bus.recv())
        .await
        .expect("a frame within 2 s")
        .expect("no i/o error")
}

#[tokio::test]
async fn every_node_sees_every_frame() {
    let spec = private_bus(47911);
    let a = Bus::open(&spec).unwrap();
    let b = Bus::open(&spec).unwrap();
    let frame = CanFrame::new(0x203, &[0x0F, 0, 1, 2, 3, 4]).unwrap();
    a.send(&frame).await.unwrap();
    assert_eq!(next(&b).await, frame, "the other node receives it");
    assert_eq!(next(&a).await, frame, "the sender receives its own frame");
    assert_eq!(a.sent(), 1);
}

#[tokio::test]
async fn malformed_datagrams_are_dropped_and_counted() {
    let spec = private_bus(47912);
    let bus = Bus::open(&spec).unwrap();
    let raw = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    raw.set_multicast_ttl_v4(0).unwrap();
    let dest = "239.255.74.9:47912";
    // DLC 9, and a length that disagrees with the DLC.
    raw.send_to(&[0, 0, 1, 0x85, 9, 0, 0, 0, 0, 0, 0, 0, 0, 0], dest)
        .unwrap();
    raw.send_to(&[0, 0, 1, 0x85, 2, 0], dest).unwrap();
    raw.send_to(&[0, 0, 0, 0x80, 0], dest).unwrap();
    let f = next(&bus).await;
    assert_eq!(f.id(), 0x080, "the valid SYNC after two bad datagrams");
    assert_eq!(bus.malformed(), 2);
}

#[tokio::test]
async fn socketcan_backend_opens_where_the_kernel_has_can() {
    // The CI kernel has no CAN support (CONFIG_CAN is off); the backend is only
    // exercised where a vcan0 interface exists.
    match Bus::open(&BusSpec::SocketCan("vcan0".into())) {
        Ok(bus) => {
            let f = CanFrame::new(0x701, &[0x05]).unwrap();
            bus.send(&f).await.unwrap();
        }
        Err(e) => eprintln!("SKIPPED socketcan test: {e} (no vcan0 on this machine)"),
    }
}
