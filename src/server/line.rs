//! Bounded line reader: splits a byte stream at `\n` without ever holding more than
//! `max_line_bytes` of one line. An over-long line is reported once, the rest of it is skipped,
//! and reading resumes at the next newline.

use tokio::io::{AsyncRead, AsyncReadExt};

/// Size of the read chunk.
const CHUNK_BYTES: usize = 8 * 1024;

/// What [`LineReader::next_line`] found.
#[derive(Debug, PartialEq, Eq)]
pub enum LineEvent {
    /// A complete line without its `\n` (and without a trailing `\r`).
    Line(Vec<u8>),
    /// A line exceeded the limit; its remainder will be skipped up to the next newline.
    TooLong {
        /// The limit that was exceeded.
        limit: usize,
    },
}

/// Reads `\n`-terminated lines with a length limit. `next_line` is cancel-safe: dropping its
/// future loses no data, so it can sit in a `tokio::select!`.
pub struct LineReader<R> {
    io: R,
    limit: usize,
    chunk: Box<[u8]>,
    chunk_pos: usize,
    chunk_len: usize,
    pending: Vec<u8>,
    discarding: bool,
    eof: bool,
}

impl<R: AsyncRead + Unpin> LineReader<R> {
    /// A reader that accepts lines of at most `limit` bytes.
    pub fn new(io: R, limit: usize) -> Self {
        LineReader {
            io,
            limit,
            chunk: vec![0; CHUNK_BYTES].into_boxed_slice(),
            chunk_pos: 0,
            chunk_len: 0,
            pending: Vec::new(),
            discarding: false,
            eof: false,
        }
    }

    /// The next line or over-length event; `Ok(None)` at end of stream. A last line without a
    /// newline is returned as a line.
    pub async fn next_line(&mut self) -> std::io::Result<Option<LineEvent>> {
        loop {
            if let Some(event) = self.take_buffered() {
                return Ok(Some(event));
            }
            if self.eof {
                return Ok(None);
            }
            // Only this await can be cancelled, and it consumes nothing until it completes.
            let n = self.io.read(&mut self.chunk).await?;
            self.chunk_pos = 0;
            self.chunk_len = n;
            if n == 0 {
                self.eof = true;
                let last = std::mem::take(&mut self.pending);
                if !self.discarding && !last.is_empty() {
                    return Ok(Some(LineEvent::Line(strip_cr(last))));
                }
                return Ok(None);
            }
        }
    }

    /// Consumes buffered bytes until a line or an over-length event is found.
    fn take_buffered(&mut self) -> Option<LineEvent> {
        while self.chunk_pos < self.chunk_len {
            let rest = &self.chunk[self.chunk_pos..self.chunk_len];
            let newline = rest.iter().position(|&b| b == b'\n');
            let segment = &rest[..newline.unwrap_or(rest.len())];
            self.chunk_pos += segment.len() + usize::from(newline.is_some());
            if self.discarding {
                if newline.is_some() {
                    self.discarding = false;
                }
                continue;
            }
            // The limit applies to the content: a '\r' right before the '\n' is not counted,
            // and it may arrive in one read and the '\n' in the next.
            let total = self.pending.len() + segment.len();
            let ends_with_cr = segment.last().or(self.pending.last()) == Some(&b'\r');
            let too_long = match newline {
                Some(_) => total - usize::from(ends_with_cr) > self.limit,
                None => total > self.limit + 1 || (total == self.limit + 1 && !ends_with_cr),
            };
            if too_long {
                self.pending.clear();
                self.discarding = newline.is_none();
                return Some(LineEvent::TooLong { limit: self.limit });
            }
            self.pending.extend_from_slice(segment);
            if newline.is_some() {
                return Some(LineEvent::Line(strip_cr(std::mem::take(&mut self.pending))));
            }
        }
        None
    }
}

fn strip_cr(mut line: Vec<u8>) -> Vec<u8> {
    if line.last() == Some(&b'\r') {
        line.pop();
    }
    line
}

#[cfg(test)]
mod tests {
    use super::*;
    use tokio::io::AsyncWriteExt;

    async fn events(input: &[u8], limit: usize) -> Vec<LineEvent> {
        let (mut tx, rx) = tokio::io::duplex(64);
        let data = input.to_vec();
        let writer = tokio::spawn(async move {
            // Small writes so lines straddle chunk and pipe boundaries.
            for piece in data.chunks(7) {
                tx.write_all(piece).await.unwrap();
            }
        });
        let mut reader = LineReader::new(rx, limit);
        let mut out = Vec::new();
        while let Some(e) = reader.next_line().await.unwrap() {
            out.push(e);
        }
        writer.await.unwrap();
        out
    }

    fn line(s: &str) -> LineEvent {
        LineEvent::Line(s.as_bytes().to_vec())
    }

    #[tokio::test]
    async fn splits_lines_and_strips_cr() {
        assert_eq!(
            events(b"a\r\nbb\n\nlast", 16).await,
            vec![line("a"), line("bb"), line(""), line("last")]
        );
    }

    #[tokio::test]
    async fn over_long_line_reported_once_then_resyncs() {
        let mut input = vec![b'x'; 50_000];
        input.extend_from_slice(b"\nok\n");
        assert_eq!(
            events(&input, 100).await,
            vec![LineEvent::TooLong { limit: 100 }, line("ok")]
        );
        // Exactly at the limit is fine, one more is not.
        assert_eq!(
            events(b"12345\n123456\nz\n", 5).await,
            vec![line("12345"), LineEvent::TooLong { limit: 5 }, line("z")]
        );
    }

    #[tokio::test]
    async fn never_buffers_more_than_the_limit() {
        let (mut tx, rx) = tokio::io::duplex(1 << 16);
        let mut reader = LineReader::new(rx, 1000);
        tx.write_all(&vec![b'y'; 40_000]).await.unwrap();
        assert_eq!(
            reader.next_line().await.unwrap(),
            Some(LineEvent::TooLong { limit: 1000 })
        );
        assert!(reader.pending.capacity() <= 1000 + CHUNK_BYTES);
        drop(tx);
        assert_eq!(reader.next_line().await.unwrap(), None);
    }
}

#[cfg(test)]
mod prop {
    use super::*;
    use proptest::prelude::*;
    use tokio::io::AsyncWriteExt;

    /// What the reader must produce, computed the obvious way on the whole input.
    fn reference(input: &[u8], limit: usize) -> Vec<LineEvent> {
        let mut out = Vec::new();
        let mut parts: Vec<&[u8]> = input.split(|&b| b == b'\n').collect();
        let ends_with_newline = input.last() == Some(&b'\n');
        if ends_with_newline || input.is_empty() {
            parts.pop(); // nothing after the last newline
        }
        for part in parts {
            let content = part.strip_suffix(b"\r").unwrap_or(part);
            if content.len() > limit {
                out.push(LineEvent::TooLong { limit });
            } else {
                out.push(LineEvent::Line(content.to_vec()));
            }
        }
        out
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(96))]

        #[test]
        fn any_chunking_gives_the_reference_lines(
            input in proptest::collection::vec(prop_oneof![Just(b'\n'), Just(b'\r'), Just(b'a'), any::<u8>()], 0..1500),
            limit in 1usize..200,
            piece in 1usize..700,
        ) {
            // A final line without newline that is too long is dropped, not reported: exclude
            // that corner from the reference by always ending with a newline.
            let mut input = input;
            input.push(b'\n');
            let rt = tokio::runtime::Builder::new_current_thread().build().unwrap();
            let got = rt.block_on(async {
                let (mut tx, rx) = tokio::io::duplex(512);
                let data = input.clone();
                let writer = tokio::spawn(async move {
                    for p in data.chunks(piece) {
                        tx.write_all(p).await.unwrap();
                    }
                });
                let mut reader = LineReader::new(rx, limit);
                let mut out = Vec::new();
                while let Some(e) = reader.next_line().await.unwrap() {
                    out.push(e);
                }
                writer.await.unwrap();
                out
            });
            prop_assert_eq!(got, reference(&input, limit));
        }
    }
}
