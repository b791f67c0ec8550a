//! The virtual CAN bus datagram: one classic frame per UDP datagram (DESIGN.md §2.3).
//!
//! Layout: `can_id` as u32 big-endian (SocketCAN flag bits included), one
//! byte DLC, then DLC data bytes. Nothing else is in the datagram.

use crate::canopen::CanFrame;
use crate::Error;

/// Largest datagram: 4 bytes identifier, 1 byte DLC, 8 data bytes.
pub const MAX_DATAGRAM: usize = 13;

/// Default multicast group of the virtual bus.
pub const DEFAULT_GROUP: [u8; 4] = [239, 255, 74, 1];

/// Writes `frame` into `buf` and returns the datagram's length.
pub fn encode(frame: &CanFrame, buf: &mut [u8; MAX_DATAGRAM]) -> usize {
    buf[0..4].copy_from_slice(&frame.can_id.to_be_bytes());
    buf[4] = frame.len;
    let n = usize::from(frame.len.min(8));
    buf[5..5 + n].copy_from_slice(&frame.data[..n]);
    5 + n
}

/// Reads one frame from a datagram; anything malformed is an error and no frame.
pub fn decode(datagram: &[u8]) -> Result<CanFrame, Error> {
    if datagram.len() < 5 {
        return Err(Error::TooShort {
            what: "virtual can datagram",
            got: datagram.len(),
            need: 5,
        });
    }
    let can_id = u32::from_be_bytes([datagram[0], datagram[1], datagram[2], datagram[3]]);
    let dlc = datagram[4];
    if dlc > 8 {
        return Err(Error::Invalid {
            what: "virtual can datagram",
            detail: format!("dlc {dlc} exceeds 8 for a classic frame"),
        });
    }
    if datagram.len() != 5 + usize::from(dlc) {
        return Err(Error::Invalid {
            what: "virtual can datagram",
            detail: format!(
                "{} bytes but dlc {dlc} needs exactly {}",
                datagram.len(),
                5 + usize::from(dlc)
            ),
        });
    }
    CanFrame::from_raw(can_id, &datagram[5..])
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn datagram_layout_is_big_endian_id_then_dlc_then_data() {
        let f = CanFrame::new(0x203, &[0x0F, 0x00, 1, 2, 3, 4]).unwrap();
        let mut buf = [0; MAX_DATAGRAM];
        let n = encode(&f, &mut buf);
        assert_eq!(&buf[..n], &[0, 0, 0x02, 0x03, 6, 0x0F, 0, 1, 2, 3, 4]);
    }

    #[test]
    fn malformed_datagrams_are_rejected() {
        assert!(decode(&[0, 0, 1]).is_err());
        assert!(decode(&[0, 0, 0, 0x80, 9, 0, 0, 0, 0, 0, 0, 0, 0, 0]).is_err());
        assert!(decode(&[0, 0, 0, 0x80, 2, 1]).is_err());
        assert!(decode(&[0, 0, 0, 0x80, 0, 1]).is_err());
    }

    proptest! {
        #[test]
        fn any_frame_round_trips(id in 0u32..0x800, data in proptest::collection::vec(any::<u8>(), 0..=8)) {
            let f = CanFrame::from_raw(id, &data).unwrap();
            let mut buf = [0; MAX_DATAGRAM];
            let n = encode(&f, &mut buf);
            prop_assert_eq!(decode(&buf[..n]).unwrap(), f);
        }

        #[test]
        fn decode_never_panics(bytes in proptest::collection::vec(any::<u8>(), 0..20)) {
            let _ = decode(&bytes);
        }
    }
}
