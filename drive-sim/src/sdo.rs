//! The SDO server of one drive: expedited and segmented upload and download over an object dictionary.
//!
//! The transfer protocol (CiA 301 §7.2.4.3) is kept apart from the
//! dictionary's contents: [`SdoServer`] holds only the state of the transfer
//! under way, and reads and writes values through [`ObjectDictionary`].

use proto::canopen::{sdo_abort, CanFrame, SdoRequest, SdoResponse};

/// Access to the values of an object dictionary, as an SDO server needs it.
///
/// Errors are CiA 301 SDO abort codes ([`proto::canopen::sdo_abort`]).
pub trait ObjectDictionary {
    /// The value of `index`/`sub`, little-endian.
    fn read(&self, index: u16, sub: u8) -> Result<Vec<u8>, u32>;
    /// Writes `data` (little-endian) to `index`/`sub`.
    fn write(&mut self, index: u16, sub: u8, data: &[u8]) -> Result<(), u32>;
}

/// The transfer an SDO server is in the middle of.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
enum Transfer {
    /// No segmented transfer is under way.
    #[default]
    Idle,
    /// A segmented upload: the whole value was read at initiation.
    Upload {
        index: u16,
        sub: u8,
        data: Vec<u8>,
        sent: usize,
        toggle: bool,
    },
    /// A segmented download: bytes are gathered until the last segment.
    Download {
        index: u16,
        sub: u8,
        size: u32,
        data: Vec<u8>,
        toggle: bool,
    },
}

/// One SDO server channel (a drive has exactly one).
#[derive(Debug, Clone, Default)]
pub struct SdoServer {
    /// The segmented transfer under way, so segments are checked against it.
    transfer: Transfer,
}

impl SdoServer {
    /// A server with no transfer under way.
    pub fn new() -> Self {
        Self::default()
    }

    /// Forgets any transfer under way (NMT reset).
    pub fn reset(&mut self) {
        self.transfer = Transfer::Idle;
    }

    /// Whether a segmented transfer is under way.
    pub fn busy(&self) -> bool {
        self.transfer != Transfer::Idle
    }

    /// Answers one request frame; `None` when no answer is due (a client abort).
    pub fn handle(
        &mut self,
        frame: &CanFrame,
        od: &mut impl ObjectDictionary,
    ) -> Option<SdoResponse> {
        let request = match SdoRequest::decode(frame) {
            Ok(r) => r,
            Err(_) => {
                // A wrong length or an unknown command specifier: abort, naming
                // the object the frame's bytes point at where it has them.
                self.transfer = Transfer::Idle;
                let p = frame.payload();
                let (index, sub) = if p.len() >= 4 {
                    (u16::from_le_bytes([p[1], p[2]]), p[3])
                } else {
                    (0, 0)
                };
                return Some(abort(index, sub, sdo_abort::INVALID_COMMAND));
            }
        };
        Some(match request {
            SdoRequest::Upload { index, sub } => {
                self.transfer = Transfer::Idle;
                match od.read(index, sub) {
                    Err(code) => abort(index, sub, code),
                    Ok(data) if data.len() <= 4 && !data.is_empty() => {
                        SdoResponse::Upload { index, sub, data }
                    }
                    Ok(data) => {
                        let size = data.len() as u32;
                        self.transfer = Transfer::Upload {
                            index,
                            sub,
                            data,
                            sent: 0,
                            toggle: false,
                        };
                        SdoResponse::UploadInitiate { index, sub, size }
                    }
                }
            }
            SdoRequest::UploadSegment { toggle } => self.upload_segment(toggle),
            SdoRequest::Download { index, sub, data } => {
                self.transfer = Transfer::Idle;
                match od.write(index, sub, &data) {
                    Ok(()) => SdoResponse::Download { index, sub },
                    Err(code) => abort(index, sub, code),
                }
            }
            SdoRequest::DownloadInitiate { index, sub, size } => {
                self.transfer = Transfer::Idle;
                // Refuse at once what could never be written, rather than after
                // the client has sent every segment.
                match od.read(index, sub) {
                    Err(code) => abort(index, sub, code),
                    Ok(_) => {
                        self.transfer = Transfer::Download {
                            index,
                            sub,
                            size,
                            data: Vec::new(),
                            toggle: false,
                        };
                        SdoResponse::Download { index, sub }
                    }
                }
            }
            SdoRequest::DownloadSegment { toggle, data, last } => {
                self.download_segment(toggle, &data, last, od)
            }
            SdoRequest::Abort { .. } => {
                self.transfer = Transfer::Idle;
                return None;
            }
        })
    }

    fn upload_segment(&mut self, toggle: bool) -> SdoResponse {
        let Transfer::Upload {
            index,
            sub,
            data,
            sent,
            toggle: expected,
        } = &mut self.transfer
        else {
            self.transfer = Transfer::Idle;
            return abort(0, 0, sdo_abort::INVALID_COMMAND);
        };
        if toggle != *expected {
            let (index, sub) = (*index, *sub);
            self.transfer = Transfer::Idle;
            return abort(index, sub, sdo_abort::TOGGLE_BIT);
        }
        let end = (*sent + 7).min(data.len());
        let chunk = data[*sent..end].to_vec();
        *sent = end;
        *expected = !*expected;
        let last = end == data.len();
        if last {
            self.transfer = Transfer::Idle;
        }
        SdoResponse::UploadSegment {
            toggle,
            data: chunk,
            last,
        }
    }

    fn download_segment(
        &mut self,
        toggle: bool,
        bytes: &[u8],
        last: bool,
        od: &mut impl ObjectDictionary,
    ) -> SdoResponse {
        let Transfer::Download {
            index,
            sub,
            size,
            data,
            toggle: expected,
        } = &mut self.transfer
        else {
            self.transfer = Transfer::Idle;
            return abort(0, 0, sdo_abort::INVALID_COMMAND);
        };
        let (index, sub, size) = (*index, *sub, *size);
        if toggle != *expected {
            self.transfer = Transfer::Idle;
            return abort(index, sub, sdo_abort::TOGGLE_BIT);
        }
        data.extend_from_slice(bytes);
        *expected = !*expected;
        if size != 0 && data.len() > size as usize {
            self.transfer = Transfer::Idle;
            return abort(index, sub, sdo_abort::LENGTH_MISMATCH);
        }
        if !last {
            return SdoResponse::DownloadSegment { toggle };
        }
        let value = std::mem::take(data);
        self.transfer = Transfer::Idle;
        if size != 0 && value.len() != size as usize {
            return abort(index, sub, sdo_abort::LENGTH_MISMATCH);
        }
        match od.write(index, sub, &value) {
            Ok(()) => SdoResponse::DownloadSegment { toggle },
            Err(code) => abort(index, sub, code),
        }
    }
}

fn abort(index: u16, sub: u8, code: u32) -> SdoResponse {
    SdoResponse::Abort { index, sub, code }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A dictionary with one u16 at 0x2001 (rw), a string at 0x1008 (ro) and
    /// a 10-byte domain at 0x2002 (rw).
    struct Od {
        value: u16,
        domain: Vec<u8>,
    }

    impl ObjectDictionary for Od {
        fn read(&self, index: u16, sub: u8) -> Result<Vec<u8>, u32> {
            match (index, sub) {
                (0x2001, 0) => Ok(self.value.to_le_bytes().to_vec()),
                (0x2001, _) | (0x1008, _) | (0x2002, _) if sub != 0 => Err(sdo_abort::NO_SUB_INDEX),
                (0x1008, 0) => Ok(b"modarm J110 swing".to_vec()),
                (0x2002, 0) => Ok(self.domain.clone()),
                _ => Err(sdo_abort::NO_OBJECT),
            }
        }

        fn write(&mut self, index: u16, sub: u8, data: &[u8]) -> Result<(), u32> {
            self.read(index, sub)?;
            match index {
                0x2001 => {
                    let v: [u8; 2] = data.try_into().map_err(|_| sdo_abort::LENGTH_MISMATCH)?;
                    self.value = u16::from_le_bytes(v);
                    Ok(())
                }
                0x2002 => {
                    self.domain = data.to_vec();
                    Ok(())
                }
                _ => Err(sdo_abort::READ_ONLY),
            }
        }
    }

    fn od() -> Od {
        Od {
            value: 7,
            domain: vec![0; 10],
        }
    }

    fn raw(bytes: [u8; 8]) -> CanFrame {
        CanFrame::new(0x601, &bytes).unwrap()
    }

    fn reply(server: &mut SdoServer, od: &mut Od, bytes: [u8; 8]) -> [u8; 8] {
        let r = server.handle(&raw(bytes), od).expect("a response");
        r.frame(1).unwrap().data
    }

    #[test]
    fn expedited_upload_and_download_at_byte_level() {
        let (mut s, mut od) = (SdoServer::new(), od());
        assert_eq!(
            reply(&mut s, &mut od, [0x40, 0x01, 0x20, 0, 0, 0, 0, 0]),
            [0x4B, 0x01, 0x20, 0, 7, 0, 0, 0]
        );
        assert_eq!(
            reply(&mut s, &mut od, [0x2B, 0x01, 0x20, 0, 0x34, 0x12, 0, 0]),
            [0x60, 0x01, 0x20, 0, 0, 0, 0, 0]
        );
        assert_eq!(od.value, 0x1234);
    }

    #[test]
    fn segmented_upload_alternates_toggle_and_ends_with_last() {
        let (mut s, mut od) = (SdoServer::new(), od());
        let init = reply(&mut s, &mut od, [0x40, 0x08, 0x10, 0, 0, 0, 0, 0]);
        assert_eq!(init, [0x41, 0x08, 0x10, 0, 17, 0, 0, 0]);
        let s1 = reply(&mut s, &mut od, [0x60, 0, 0, 0, 0, 0, 0, 0]);
        assert_eq!(s1, [0x00, b'm', b'o', b'd', b'a', b'r', b'm', b' ']);
        let s2 = reply(&mut s, &mut od, [0x70, 0, 0, 0, 0, 0, 0, 0]);
        assert_eq!(s2, [0x10, b'J', b'1', b'1', b'0', b' ', b's', b'w']);
        let s3 = reply(&mut s, &mut od, [0x60, 0, 0, 0, 0, 0, 0, 0]);
        // Three bytes left: 4 unused (n = 4 << 1), last bit set.
        assert_eq!(s3, [0x09, b'i', b'n', b'g', 0, 0, 0, 0]);
        assert!(!s.busy());
    }

    #[test]
    fn wrong_toggle_aborts_the_upload() {
        let (mut s, mut od) = (SdoServer::new(), od());
        reply(&mut s, &mut od, [0x40, 0x08, 0x10, 0, 0, 0, 0, 0]);
        let r = reply(&mut s, &mut od, [0x70, 0, 0, 0, 0, 0, 0, 0]);
        assert_eq!(r, [0x80, 0x08, 0x10, 0, 0x00, 0x00, 0x03, 0x05]);
        assert!(!s.busy());
    }

    #[test]
    fn segmented_download_writes_on_the_last_segment() {
        let (mut s, mut od) = (SdoServer::new(), od());
        let init = reply(&mut s, &mut od, [0x21, 0x02, 0x20, 0, 10, 0, 0, 0]);
        assert_eq!(init, [0x60, 0x02, 0x20, 0, 0, 0, 0, 0]);
        let a1 = reply(&mut s, &mut od, [0x00, 1, 2, 3, 4, 5, 6, 7]);
        assert_eq!(a1[0], 0x20);
        assert_eq!(od.domain, vec![0; 10], "nothing is written before the end");
        // Three bytes, four unused, last: 0x10 | 4 << 1 | 1.
        let a2 = reply(&mut s, &mut od, [0x19, 8, 9, 10, 0, 0, 0, 0]);
        assert_eq!(a2[0], 0x30);
        assert_eq!(od.domain, (1..=10).collect::<Vec<u8>>());
    }

    #[test]
    fn download_length_mismatch_and_abort_codes() {
        let (mut s, mut od) = (SdoServer::new(), od());
        let code = |f: [u8; 8]| u32::from_le_bytes([f[4], f[5], f[6], f[7]]);
        let r = reply(&mut s, &mut od, [0x21, 0x02, 0x20, 0, 3, 0, 0, 0]);
        assert_eq!(r[0], 0x60);
        let r = reply(&mut s, &mut od, [0x00, 1, 2, 3, 4, 5, 6, 7]);
        assert_eq!(code(r), sdo_abort::LENGTH_MISMATCH);
        let r = reply(&mut s, &mut od, [0x40, 0x34, 0x12, 0, 0, 0, 0, 0]);
        assert_eq!(r[..4], [0x80, 0x34, 0x12, 0]);
        assert_eq!(code(r), sdo_abort::NO_OBJECT);
        let r = reply(&mut s, &mut od, [0x40, 0x01, 0x20, 5, 0, 0, 0, 0]);
        assert_eq!(code(r), sdo_abort::NO_SUB_INDEX);
        let r = reply(&mut s, &mut od, [0x2F, 0x08, 0x10, 0, 1, 0, 0, 0]);
        assert_eq!(code(r), sdo_abort::READ_ONLY);
        let r = reply(&mut s, &mut od, [0xE0, 0x01, 0x20, 0, 0, 0, 0, 0]);
        assert_eq!(code(r), sdo_abort::INVALID_COMMAND);
        // A segment without a transfer under way is an invalid command too.
        let r = reply(&mut s, &mut od, [0x60, 0, 0, 0, 0, 0, 0, 0]);
        assert_eq!(code(r), sdo_abort::INVALID_COMMAND);
        assert_eq!(od.value, 7, "nothing changed");
    }

    #[test]
    fn client_abort_ends_the_transfer_silently() {
        let (mut s, mut od) = (SdoServer::new(), od());
        reply(&mut s, &mut od, [0x40, 0x08, 0x10, 0, 0, 0, 0, 0]);
        assert!(s.busy());
        let abort = raw([0x80, 0x08, 0x10, 0, 0, 0, 0x04, 0x05]);
        assert!(s.handle(&abort, &mut od).is_none());
        assert!(!s.busy());
    }
}
