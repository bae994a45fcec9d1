//! An `.rrd` file sink that stores Rerun's messages without compressing them.
//!
//! Rerun 0.36's own `FileSink` LZ4-compresses every message and offers no way
//! out; on the daemon's per-frame maps (a 16-bit disparity, an 8-bit error map,
//! a depth image) that compression costs CPU per frame (docs/rerun.md, "Overhead"), taken
//! from inference when the engine keeps every core busy. This sink writes
//! the same stream format (header, messages, end marker, and on request the footer with the
//! chunk manifest) with compression off, which every Rerun 0.36 reader accepts; the file is
//! larger (see `docs/rerun.md`); `rerun rrd optimize in.rrd > out.rrd` compacts and compresses
//! it and adds the manifest. The file is written with `O_DIRECT` where the filesystem allows it
//! ([`DirectFile`]): past the page cache, which takes the kernel's copy and its writeback off
//! the cores the engine runs on.

use std::path::{Path, PathBuf};
use std::sync::mpsc::{self, Receiver, RecvTimeoutError, SyncSender};
use std::thread::JoinHandle;
use std::time::Duration;

use rerun::external::re_build_info::CrateVersion;
use rerun::external::re_log_encoding::{EncodeError, Encoder, EncodingOptions};
use rerun::log::LogMsg;
use rerun::sink::{LogSink, SinkFlushError};

use super::direct_file::{DirectFile, WriteMode};

/// Messages (chunks) queued between Rerun's batcher and the writer thread; when
/// the disk is slower, the batcher waits, then the daemon's own queue drops frames.
const QUEUE_MESSAGES: usize = 1024;

/// Why the file sink could not start.
#[derive(Debug, thiserror::Error)]
pub enum RrdFileError {
    #[error("could not create the Rerun file {path}")]
    Create {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("could not write the header of the Rerun file {path}")]
    Header {
        path: PathBuf,
        #[source]
        source: EncodeError,
    },
    #[error("could not start the thread that writes the Rerun file {path}")]
    Thread {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
}

enum Command {
    Write(LogMsg),
    Flush(SyncSender<Result<(), String>>),
}

/// Writes Rerun messages, uncompressed, to one `.rrd` file on a thread of its
/// own (`scv-rrd-writer`). Dropping the sink ends the stream (with the footer, if asked for)
/// and closes the file.
pub struct UncompressedFileSink {
    /// `None` once dropping has begun.
    sender: Option<SyncSender<Command>>,
    writer: Option<JoinHandle<()>>,
    path: PathBuf,
}

impl UncompressedFileSink {
    /// Creates (or truncates) `path`, writes the stream header and starts the writer thread.
    /// With `footer`, the file ends with Rerun's chunk manifest (kept in memory until then).
    ///
    /// The thread inherits the caller's scheduling priority.
    pub fn create(path: &Path, footer: bool) -> Result<Self, RrdFileError> {
        let file = DirectFile::create(path, WriteMode::Direct, super::priority::pause).map_err(
            |source| RrdFileError::Create {
                path: path.to_owned(),
                source,
            },
        )?;
        let mut encoder = Encoder::new_eager(
            CrateVersion::LOCAL,
            EncodingOptions::PROTOBUF_UNCOMPRESSED,
            file,
        )
        .map_err(|source| RrdFileError::Header {
            path: path.to_owned(),
            source,
        })?;
        if !footer {
            encoder.do_not_emit_footer();
        }
        let (sender, receiver) = mpsc::sync_channel(QUEUE_MESSAGES);
        let thread_path = path.to_owned();
        let writer = std::thread::Builder::new()
            .name("scv-rrd-writer".to_owned())
            .spawn(move || write_messages(&thread_path, encoder, &receiver))
            .map_err(|source| RrdFileError::Thread {
                path: path.to_owned(),
                source,
            })?;
        Ok(Self {
            sender: Some(sender),
            writer: Some(writer),
            path: path.to_owned(),
        })
    }
}

/// The writer thread: appends every message; after the first failure it says
/// so once and discards the rest (the daemon goes on); at the end, the end marker (and footer).
fn write_messages(path: &Path, mut encoder: Encoder<DirectFile>, receiver: &Receiver<Command>) {
    let mut failure: Option<String> = None;
    let fail = |failure: &mut Option<String>, what: &str, err: &EncodeError| {
        let message = format!("{what} the Rerun file {} failed: {err}", path.display());
        eprintln!("scvd: warning: {message}; later Rerun messages for it are discarded");
        *failure = Some(message);
    };
    for command in receiver {
        match command {
            Command::Write(msg) => {
                if failure.is_none()
                    && let Err(err) = encoder.append(&msg)
                {
                    fail(&mut failure, "writing to", &err);
                }
            }
            Command::Flush(done) => {
                if failure.is_none()
                    && let Err(err) = encoder.flush_blocking()
                {
                    fail(&mut failure, "flushing", &err);
                }
                done.send(failure.clone().map_or(Ok(()), Err)).ok();
            }
        }
    }
    if failure.is_none() {
        let finished = encoder.finish().and_then(|()| encoder.flush_blocking());
        if let Err(err) = finished {
            fail(&mut failure, "finishing", &err);
        }
    }
}

impl LogSink for UncompressedFileSink {
    fn send(&self, msg: LogMsg) {
        if let Some(sender) = &self.sender {
            // A closed channel means the writer is gone; it has said why.
            sender.send(Command::Write(msg)).ok();
        }
    }

    fn flush_blocking(&self, timeout: Duration) -> Result<(), SinkFlushError> {
        let gone = || {
            SinkFlushError::failed(format!(
                "the writer of the Rerun file {} has stopped",
                self.path.display()
            ))
        };
        let sender = self.sender.as_ref().ok_or_else(gone)?;
        let (done_tx, done_rx) = mpsc::sync_channel(1);
        sender.send(Command::Flush(done_tx)).map_err(|_| gone())?;
        match done_rx.recv_timeout(timeout) {
            Ok(result) => result.map_err(SinkFlushError::failed),
            Err(RecvTimeoutError::Timeout) => Err(SinkFlushError::Timeout),
            Err(RecvTimeoutError::Disconnected) => Err(gone()),
        }
    }

    fn defers_finalization_to_shutdown(&self) -> bool {
        true
    }
}

impl Drop for UncompressedFileSink {
    fn drop(&mut self) {
        // Closing the channel lets the writer drain it, end the stream and stop.
        self.sender.take();
        if let Some(writer) = self.writer.take() {
            writer.join().ok();
        }
    }
}
