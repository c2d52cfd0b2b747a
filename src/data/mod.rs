//! Readers and writers of annotation data, and the sample builder that turns
//! tracks into forecasting samples.

pub mod csv;
pub mod jaad;
// pub mod mot; // MOTChallenge reader/writer: added by its author at merge.
pub mod samples;
pub mod splits;
