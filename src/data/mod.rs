//! Readers and writers of annotation data, and the sample builder that turns
//! tracks into forecasting samples.

pub mod atomic;
pub mod csv;
pub mod ffmpeg_log;
pub mod flo;
pub mod forecasts;
pub mod image_folder;
pub mod jaad;
pub mod live;
pub mod lock;
pub mod mot;
pub mod poses;
pub mod progress;
pub mod samples;
pub mod splits;
pub mod timebase;
pub mod tracks;
pub mod video;
pub mod video_writer;
