//! One error type for the library. Every variant names what the user has to
//! look at: the file, the tensor, the op, and what was expected against found.

use std::path::PathBuf;

pub type Result<T, E = Error> = std::result::Result<T, E>;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },

    /// A weights or tensor file that cannot be used as it is.
    #[error("{}: {msg}", path.display())]
    File { path: PathBuf, msg: String },

    /// A text or XML file with something unusable at a known place. `line`
    /// and `column` are 1-based, as editors count.
    #[error("{}:{line}:{column}: {msg}", path.display())]
    Parse {
        path: PathBuf,
        line: usize,
        column: usize,
        msg: String,
    },

    /// A text file (detections, tracks) with a line that cannot be used.
    /// `line` is 1-based, as editors count.
    #[error("{}:{line}: {msg}", path.display())]
    Line {
        path: PathBuf,
        line: usize,
        msg: String,
    },

    /// A named tensor with the wrong shape, dtype or content.
    #[error("{}: tensor `{tensor}`: {msg}", path.display())]
    Tensor {
        path: PathBuf,
        tensor: String,
        msg: String,
    },

    /// An op called with arguments that do not fit together.
    #[error("{op}: {msg}")]
    Op { op: &'static str, msg: String },

    /// No adapter, a device that could not be created, a validation error.
    #[error("gpu: {0}")]
    Gpu(String),

    /// A video that cannot be opened or decoded; `frame` is the 0-based index
    /// of the frame being decoded when the failure happened.
    #[error("{}{}: {msg}", path.display(), frame.map(|f| format!(" (frame {f})")).unwrap_or_default())]
    Video {
        path: PathBuf,
        frame: Option<usize>,
        msg: String,
    },

    #[error("{0}")]
    Invalid(String),
}

impl Error {
    /// The same error, naming `to` where it named `from` (a staged
    /// temporary the user never gave, for the output it stands for).
    pub fn naming(mut self, from: &std::path::Path, to: &std::path::Path) -> Self {
        match &mut self {
            Error::Io { path, .. }
            | Error::File { path, .. }
            | Error::Parse { path, .. }
            | Error::Line { path, .. }
            | Error::Tensor { path, .. }
            | Error::Video { path, .. }
                if path == from =>
            {
                *path = to.to_path_buf();
            }
            _ => {}
        }
        self
    }

    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io {
            path: path.into(),
            source,
        }
    }

    pub fn file(path: impl Into<PathBuf>, msg: impl Into<String>) -> Self {
        Error::File {
            path: path.into(),
            msg: msg.into(),
        }
    }

    pub fn parse(
        path: impl Into<PathBuf>,
        line: usize,
        column: usize,
        msg: impl Into<String>,
    ) -> Self {
        Error::Parse {
            path: path.into(),
            line,
            column,
            msg: msg.into(),
        }
    }

    pub fn line(path: impl Into<PathBuf>, line: usize, msg: impl Into<String>) -> Self {
        Error::Line {
            path: path.into(),
            line,
            msg: msg.into(),
        }
    }

    pub fn tensor(
        path: impl Into<PathBuf>,
        tensor: impl Into<String>,
        msg: impl Into<String>,
    ) -> Self {
        Error::Tensor {
            path: path.into(),
            tensor: tensor.into(),
            msg: msg.into(),
        }
    }

    pub fn video(path: impl Into<PathBuf>, frame: Option<usize>, msg: impl Into<String>) -> Self {
        Error::Video {
            path: path.into(),
            frame,
            msg: msg.into(),
        }
    }

    pub fn op(op: &'static str, msg: impl Into<String>) -> Self {
        Error::Op {
            op,
            msg: msg.into(),
        }
    }
}

/// `text` as an error message quotes it: whole up to 60 characters, else
/// its start and its length (a 50 MB cell must not make a 50 MB message).
pub fn quote(text: &str) -> String {
    const MAX: usize = 60;
    match text.char_indices().nth(MAX) {
        None => text.to_string(),
        Some((end, _)) => format!("{}… ({} bytes)", &text[..end], text.len()),
    }
}
