use std::path::{Path, PathBuf};

/// Every error names the file, the line where there is one, and what is wrong.
#[derive(Debug, Clone, PartialEq)]
pub struct Error {
    pub path: PathBuf,
    pub line: Option<usize>,
    pub what: String,
}

pub type Result<T> = std::result::Result<T, Error>;

impl Error {
    pub fn file(path: &Path, what: impl Into<String>) -> Error {
        Error { path: path.to_path_buf(), line: None, what: what.into() }
    }
    /// `line` is 1-based.
    pub fn line(path: &Path, line: usize, what: impl Into<String>) -> Error {
        Error { path: path.to_path_buf(), line: Some(line), what: what.into() }
    }
}

impl std::fmt::Display for Error {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self.line {
            Some(l) => write!(f, "{}:{}: {}", self.path.display(), l, self.what),
            None => write!(f, "{}: {}", self.path.display(), self.what),
        }
    }
}

impl std::error::Error for Error {}

/// Parse one whitespace-separated number, naming the field when it is not one.
pub(crate) fn parse_f64(tok: &str, field: &str, path: &Path, line: usize) -> Result<f64> {
    let v: f64 = tok
        .parse()
        .map_err(|_| Error::line(path, line, format!("{field}: '{tok}' is not a number")))?;
    if !v.is_finite() {
        return Err(Error::line(path, line, format!("{field}: '{tok}' is not finite")));
    }
    Ok(v)
}
