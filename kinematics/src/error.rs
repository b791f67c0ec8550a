//! The crate's one error type: what went wrong, in which file, where.

/// An error loading a catalog or an assembly.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Error {
    /// A file could not be read at all.
    #[error("{file}: cannot read the file: {what}")]
    Read {
        /// The path as given.
        file: String,
        /// The operating system's reason.
        what: String,
    },
    /// A file was read but its content is wrong: bad syntax, an unknown
    /// module, a missing field or an impossible chain.
    #[error("{file}: {place}: {what}")]
    Invalid {
        /// The file (a path, or `builtin:NAME` for embedded data).
        file: String,
        /// Where in the file: a line and column, or a module number.
        place: String,
        /// What is wrong and what to do about it.
        what: String,
    },
}
