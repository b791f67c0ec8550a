//! master-pc
