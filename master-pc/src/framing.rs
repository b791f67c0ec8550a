//! NDJSON framing: splits a byte stream into lines of bounded length, and survives lines that are too long.

use tokio_util::bytes::{Buf, BytesMut};
use tokio_util::codec::Decoder;

/// One unit read from a client.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Frame {
    /// A line, without its newline (and without a trailing `\r`).
    Line(String),
    /// A line longer than the limit; reported once, and the rest of it is discarded.
    TooLong,
    /// A line that is not UTF-8.
    NotUtf8,
}

/// Newline framing with a length limit. Unlike `LinesCodec`, an overlong or
/// non-UTF-8 line is a frame, not an error, so the connection stays usable.
#[derive(Debug)]
pub struct LineCodec {
    /// Longest accepted line, newline excluded.
    max: usize,
    /// Inside an overlong line: bytes up to the next newline are dropped.
    discarding: bool,
    /// Bytes of the buffer already searched for a newline.
    searched: usize,
}

impl LineCodec {
    /// A codec accepting lines of at most `max` bytes.
    pub fn new(max: usize) -> Self {
        Self {
            max,
            discarding: false,
            searched: 0,
        }
    }
}

impl Decoder for LineCodec {
    type Item = Frame;
    type Error = std::io::Error;

    fn decode(&mut self, buf: &mut BytesMut) -> Result<Option<Frame>, std::io::Error> {
        loop {
            let newline = buf[self.searched..]
                .iter()
                .position(|b| *b == b'\n')
                .map(|i| i + self.searched);
            if self.discarding {
                match newline {
                    Some(i) => {
                        buf.advance(i + 1);
                        self.searched = 0;
                        self.discarding = false;
                        continue;
                    }
                    None => {
                        buf.clear();
                        self.searched = 0;
                        return Ok(None);
                    }
                }
            }
            return Ok(match newline {
                Some(i) if i > self.max => {
                    buf.advance(i + 1);
                    self.searched = 0;
                    Some(Frame::TooLong)
                }
                Some(i) => {
                    let line = buf.split_to(i + 1);
                    self.searched = 0;
                    let mut bytes = &line[..i];
                    if bytes.last() == Some(&b'\r') {
                        bytes = &bytes[..bytes.len() - 1];
                    }
                    Some(match std::str::from_utf8(bytes) {
                        Ok(s) => Frame::Line(s.to_owned()),
                        Err(_) => Frame::NotUtf8,
                    })
                }
                None if buf.len() > self.max => {
                    buf.clear();
                    self.searched = 0;
                    self.discarding = true;
                    Some(Frame::TooLong)
                }
                None => {
                    self.searched = buf.len();
                    None
                }
            });
        }
    }

    fn decode_eof(&mut self, buf: &mut BytesMut) -> Result<Option<Frame>, std::io::Error> {
        if let Some(f) = self.decode(buf)? {
            return Ok(Some(f));
        }
        if buf.is_empty() || self.discarding {
            buf.clear();
            return Ok(None);
        }
        // A last line without its newline still counts.
        buf.extend_from_slice(b"\n");
        self.decode(buf)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frames(codec: &mut LineCodec, buf: &mut BytesMut) -> Vec<Frame> {
        let mut out = Vec::new();
        while let Some(f) = codec.decode(buf).unwrap() {
            out.push(f);
        }
        out
    }

    #[test]
    fn splits_lines_across_reads() {
        let mut c = LineCodec::new(16);
        let mut b = BytesMut::from(&b"{\"a\":1}\r\n{\"b\""[..]);
        assert_eq!(
            frames(&mut c, &mut b),
            vec![Frame::Line("{\"a\":1}".into())]
        );
        b.extend_from_slice(b":2}\n");
        assert_eq!(
            frames(&mut c, &mut b),
            vec![Frame::Line("{\"b\":2}".into())]
        );
    }

    #[test]
    fn an_overlong_line_is_reported_once_and_the_next_line_reads() {
        let mut c = LineCodec::new(8);
        let mut b = BytesMut::from(&b"0123456789abcdef"[..]);
        assert_eq!(frames(&mut c, &mut b), vec![Frame::TooLong]);
        b.extend_from_slice(b"more of the same line");
        assert_eq!(frames(&mut c, &mut b), vec![]);
        b.extend_from_slice(b"end\nok\n");
        assert_eq!(frames(&mut c, &mut b), vec![Frame::Line("ok".into())]);
        let mut b = BytesMut::from(&b"0123456789\nok\n"[..]);
        assert_eq!(
            frames(&mut c, &mut b),
            vec![Frame::TooLong, Frame::Line("ok".into())]
        );
    }

    #[test]
    fn a_line_at_the_limit_is_accepted() {
        let mut c = LineCodec::new(4);
        let mut b = BytesMut::from(&b"abcd\n"[..]);
        assert_eq!(frames(&mut c, &mut b), vec![Frame::Line("abcd".into())]);
    }

    #[test]
    fn non_utf8_is_a_frame_not_an_error() {
        let mut c = LineCodec::new(16);
        let mut b = BytesMut::from(&b"\xff\xfe\nok\n"[..]);
        assert_eq!(
            frames(&mut c, &mut b),
            vec![Frame::NotUtf8, Frame::Line("ok".into())]
        );
    }

    #[test]
    fn the_last_line_without_newline_counts_at_eof() {
        let mut c = LineCodec::new(16);
        let mut b = BytesMut::from(&b"tail"[..]);
        assert_eq!(c.decode(&mut b).unwrap(), None);
        assert_eq!(
            c.decode_eof(&mut b).unwrap(),
            Some(Frame::Line("tail".into()))
        );
        assert_eq!(c.decode_eof(&mut b).unwrap(), None);
    }
}
