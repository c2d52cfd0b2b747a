//! Readers and writers of annotation data, and the sample builder that turns
//! tracks into forecasting samples.

pub mod csv;
pub mod jaad;
pub mod mot;
pub mod samples;
pub mod splits;
pub mod video;
