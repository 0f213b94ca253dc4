//! A message at a line of the configuration: the error type of parsing and the helpers that
//! place a message at a key's span.

/// A configuration error with its location.
#[derive(Debug, thiserror::Error, PartialEq)]
#[error("{}{message}", line.map(|l| format!("line {l}: ")).unwrap_or_default())]
pub struct ConfigError {
    /// 1-based line, when known.
    pub line: Option<usize>,
    /// What is wrong (names the key).
    pub message: String,
}

/// Maps a byte offset to its 1-based line.
pub fn line_of(text: &str, offset: usize) -> usize {
    text[..offset.min(text.len())]
        .bytes()
        .filter(|&b| b == b'\n')
        .count()
        + 1
}

/// `message` at the line where `span` starts.
pub(crate) fn err_at(
    text: &str,
    span: std::ops::Range<usize>,
    message: impl Into<String>,
) -> ConfigError {
    ConfigError {
        line: Some(line_of(text, span.start)),
        message: message.into(),
    }
}

/// `message` without a line (a rule between keys, or a key that has no span).
pub(crate) fn err(message: impl Into<String>) -> ConfigError {
    ConfigError {
        line: None,
        message: message.into(),
    }
}
