//! Readers and writers of the files the pipeline consumes and produces.

pub mod video;
