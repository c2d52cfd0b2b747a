//! `dtp annotate`: machine annotation of unlabelled video (detect, DeepSORT,
//! the paper's post-filters, training samples).
//!
//! - `dtp annotate --video V [--detector D] -o tracks.txt [--samples S.csv]`
//! - `dtp annotate --videos list.txt --out-dir DIR [--shard i/N]`
//! - `dtp annotate merge --videos list.txt --out-dir D1 --out-dir D2 ... -o DIR`
//!
//! The chain and its time base are described in `annotate::job`, the batch
//! files, shards, resume and merge in `annotate::batch`. In the batch form a
//! video that cannot be annotated is reported, recorded as
//! `<stem>.failed.json`, and the batch goes on; the exit status is nonzero
//! at the end when any video of the run failed (a rerun tries them again).

use std::path::{Path, PathBuf};
use std::time::Instant;

use crate::annotate::batch::{
    combine, merge, read_video_list, status, write_failure, write_video, BatchProgress,
    BatchSummary, Settings, Shard, Status, Totals, VideoEntry,
};
use crate::annotate::job::{annotate_video, samples_csv, AnnotateParams, Annotation};
use crate::cli::options::{BackendChoice, ChainArgs};
use crate::cli::Global;
use crate::data::atomic::{check_folder_keeps_inputs, check_outputs, Outputs};
use crate::data::mot::format_mot;
use crate::data::progress::Progress;
use crate::detect::{
    fasterrcnn_detector, yolov3_detector, Detector, DetectorSpec, FileDetector, HogDetector,
    HogSettings,
};
use crate::engine::Gpu;
use crate::error::{Error, Result};
use crate::ops::Backend;

#[derive(clap::Args, Debug)]
#[command(args_conflicts_with_subcommands = true)]
pub struct Args {
    #[command(subcommand)]
    pub command: Option<Sub>,
    #[command(flatten)]
    pub run: RunArgs,
}

#[derive(clap::Subcommand, Debug)]
pub enum Sub {
    /// Gather the shards' output directories into one, as one machine
    /// would have written it (byte-identical files).
    Merge(MergeArgs),
}

#[derive(clap::Args, Debug)]
pub struct RunArgs {
    /// One input video (anything FFmpeg decodes).
    #[arg(long, conflicts_with = "videos")]
    pub video: Option<PathBuf>,
    /// Output tracks of --video, MOTChallenge text (post-filtered).
    #[arg(short, long)]
    pub output: Option<PathBuf>,
    /// Also write the training samples of --video as CSV (`dtp dataset` columns).
    #[arg(long)]
    pub samples: Option<PathBuf>,
    /// A list of videos, one path a line (relative to the list's directory).
    #[arg(long)]
    pub videos: Option<PathBuf>,
    /// Output directory of the batch form.
    #[arg(long)]
    pub out_dir: Option<PathBuf>,
    /// Only the list's videos at positions i, i+N, i+2N, ... (0-based).
    #[arg(long)]
    pub shard: Option<Shard>,
    /// `builtin` (HOG; also `hog`), `file:det.txt` (MOTChallenge detections;
    /// in the batch form a directory holding `<stem>.txt` per video),
    /// `yolov3:W.safetensors` or `fasterrcnn:W.safetensors`.
    #[arg(long, default_value = "builtin")]
    pub detector: DetectorSpec,
    /// Frame rate to use instead of the container's.
    #[arg(long, value_parser = crate::cli::bounded::range(0.1_f64, 1000.0_f64))]
    pub fps: Option<f64>,
    #[command(flatten)]
    pub chain: ChainArgs,
}

#[derive(clap::Args, Debug)]
pub struct MergeArgs {
    /// The list the shards ran on.
    #[arg(long)]
    pub videos: PathBuf,
    /// A shard's output directory (repeat for each).
    #[arg(long = "out-dir", required = true)]
    pub inputs: Vec<PathBuf>,
    /// The merged directory.
    #[arg(short, long)]
    pub output: PathBuf,
}

impl RunArgs {
    fn params(&self) -> Result<AnnotateParams> {
        Ok(self.chain.params(self.fps))
    }
}

pub fn run(args: Args, global: &Global) -> Result<()> {
    match args.command {
        Some(Sub::Merge(m)) => run_merge(m),
        None => {
            let mut a = args.run;
            a.detector = a.chain.detector(&a.detector)?;
            let bad = |m: &str| Err(Error::Invalid(format!("annotate: {m}")));
            match (&a.video, &a.videos) {
                (Some(_), None) if a.out_dir.is_some() || a.shard.is_some() => {
                    bad("--out-dir and --shard go with --videos")
                }
                (None, Some(_)) if a.output.is_some() || a.samples.is_some() => {
                    bad("-o and --samples go with --video; --videos writes into --out-dir")
                }
                (Some(v), None) => single(&a, v, global),
                (None, Some(list)) => batch(&a, list, global),
                _ => Err(Error::Invalid(
                    "annotate: give --video V -o tracks.txt, or --videos LIST --out-dir DIR".into(),
                )),
            }
        }
    }
}

/// Where detections come from: one detector shared by all videos (HOG,
/// YOLOv3), or MOTChallenge files opened per video.
enum Source<'g> {
    Shared(Box<dyn Detector + 'g>),
    /// The file (`--video`) or the directory of `<stem>.txt` files (`--videos`).
    Files(PathBuf),
}

impl<'g> Source<'g> {
    fn new(spec: &DetectorSpec, gpu: Option<&'g Gpu>) -> Result<Self> {
        let backend = gpu.map_or(Backend::Cpu, Backend::Gpu);
        Ok(match spec {
            DetectorSpec::Builtin => {
                Source::Shared(Box::new(HogDetector::new(backend, HogSettings::default())?))
            }
            DetectorSpec::YoloV3(w) => Source::Shared(yolov3_detector(w, backend)?),
            DetectorSpec::FasterRcnn(w, s) => Source::Shared(fasterrcnn_detector(w, *s, backend)?),
            DetectorSpec::File(p) => Source::Files(p.clone()),
        })
    }

    /// Annotates one video; `stem` picks its file in a directory of detections.
    fn annotate(
        &mut self,
        video: &Path,
        stem: Option<&str>,
        params: &AnnotateParams,
        progress: &mut dyn FnMut(u64, Option<u64>),
    ) -> Result<Annotation> {
        match self {
            Source::Shared(d) => annotate_video(video, d.as_mut(), params, progress),
            Source::Files(p) => {
                let path = match stem {
                    Some(s) => p.join(format!("{s}.txt")),
                    None => p.clone(),
                };
                let mut det = FileDetector::open(&path)?;
                let last = det.last_frame().unwrap_or(0) as u64;
                let a = annotate_video(video, &mut det, params, progress)?;
                if last > a.frames {
                    log::warn!(
                        "{}: detections up to frame {last}, but {} has {} frames",
                        path.display(),
                        video.display(),
                        a.frames
                    );
                }
                Ok(a)
            }
        }
    }
}

fn make_gpu(a: &RunArgs, global: &Global) -> Result<Option<Gpu>> {
    let needs =
        !matches!(a.detector, DetectorSpec::File(_)) && a.chain.backend == BackendChoice::Gpu;
    needs.then(|| global.gpu()).transpose()
}

fn single(a: &RunArgs, video: &Path, global: &Global) -> Result<()> {
    let output = a
        .output
        .as_ref()
        .ok_or_else(|| Error::Invalid("annotate --video needs -o tracks.txt".into()))?;
    let params = a.params()?;
    let mut outputs = vec![("-o", output.as_path())];
    outputs.extend(a.samples.as_deref().map(|s| ("--samples", s)));
    let mut inputs = vec![("--video", video)];
    inputs.extend(a.detector.path().map(|p| ("--detector", p)));
    check_outputs(&outputs, &inputs)?;
    let gpu = make_gpu(a, global)?;
    let mut source = Source::new(&a.detector, gpu.as_ref())?;
    let mut progress = BatchBar::new(1);
    progress.start(&video.display().to_string());
    let start = Instant::now();
    let ann = source.annotate(video, None, &params, &mut |f, t| progress.frame(f, t))?;
    progress.finish();
    // Both or neither.
    let mut out = Outputs::new();
    out.add(output, format_mot(&ann.records).as_bytes())?;
    if let Some(s) = &a.samples {
        let name = video
            .file_stem()
            .map_or("video".into(), |s| s.to_string_lossy());
        out.add(s, &samples_csv(&name, &ann))?;
    }
    out.commit()?;
    eprintln!(
        "{}: {} frames ({} tracked at {} fps), {} detections, {} tracks, {} kept ({} boxes), {} samples; {:.1} s -> {}",
        video.display(),
        ann.frames,
        ann.tracked_frames,
        ann.fps.min(15.0),
        ann.detections,
        ann.tracks,
        ann.tracks_kept,
        ann.records.len(),
        ann.samples.len(),
        start.elapsed().as_secs_f64(),
        output.display()
    );
    Ok(())
}

/// No file a batch writes in `out_dir` may be one it reads: the list, a
/// listed video, a `file:` detector's `<stem>.txt` or the weights.
fn check_batch_inputs(
    a: &RunArgs,
    list: &Path,
    entries: &[VideoEntry],
    out_dir: &Path,
) -> Result<()> {
    let detections: Vec<PathBuf> = match &a.detector {
        DetectorSpec::File(dir) => entries
            .iter()
            .map(|e| dir.join(format!("{}.txt", e.stem)))
            .collect(),
        _ => Vec::new(),
    };
    let mut inputs: Vec<(&str, &Path)> = vec![("--videos", list)];
    inputs.extend(
        entries
            .iter()
            .map(|e| ("--videos (a listed video)", e.path.as_path())),
    );
    inputs.extend(detections.iter().map(|d| ("--detector", d.as_path())));
    if !matches!(a.detector, DetectorSpec::File(_)) {
        inputs.extend(a.detector.path().map(|p| ("--detector", p)));
    }
    let mut written: std::collections::HashSet<String> =
        ["samples.csv", "summary.json"].map(String::from).into();
    for e in entries {
        for suffix in ["txt", "samples.csv", "summary.json", "failed.json"] {
            written.insert(format!("{}.{suffix}", e.stem));
        }
    }
    check_folder_keeps_inputs("--out-dir", out_dir, &|n| written.contains(n), &inputs)
}

fn batch(a: &RunArgs, list: &Path, global: &Global) -> Result<()> {
    let out_dir = a
        .out_dir
        .as_ref()
        .ok_or_else(|| Error::Invalid("annotate --videos needs --out-dir DIR".into()))?;
    let params = a.params()?;
    let entries = read_video_list(list)?;
    let shard = a.shard.unwrap_or(Shard::ALL);
    if let DetectorSpec::File(p) = &a.detector {
        if !p.is_dir() {
            return Err(Error::file(
                p,
                "with --videos, `file:` names a directory holding <stem>.txt per video",
            ));
        }
    }
    crate::data::atomic::check_output_folder("--out-dir", out_dir)?;
    check_batch_inputs(a, list, &entries, out_dir)?;
    std::fs::create_dir_all(out_dir).map_err(|e| Error::io(out_dir, e))?;
    let settings = Settings::new(&a.detector.to_string(), &params);
    let mine: Vec<&VideoEntry> = entries
        .iter()
        .enumerate()
        .filter(|(i, _)| shard.contains(*i))
        .map(|(_, e)| e)
        .collect();
    let mut totals = Totals::default();
    let mut todo = Vec::new();
    for e in &mine {
        match status(out_dir, e, Some(&settings))? {
            Status::Done(s) => totals.add(&s.counts),
            _ => todo.push(*e),
        }
    }
    let already = mine.len() - todo.len();
    eprintln!(
        "annotate: shard {shard} of {}: {} videos, {already} already done, {} to do",
        list.display(),
        mine.len(),
        todo.len()
    );
    let gpu = if todo.is_empty() {
        None
    } else {
        make_gpu(a, global)?
    };
    let mut source = if todo.is_empty() {
        None
    } else {
        Some(Source::new(&a.detector, gpu.as_ref())?)
    };
    let start = Instant::now();
    let mut progress = BatchBar::new(todo.len());
    let mut failed: Vec<&VideoEntry> = Vec::new();
    let mut frames_now = 0u64;
    for e in &todo {
        progress.start(&e.stem);
        let source = source.as_mut().expect("made when there is work");
        let result = source.annotate(&e.path, Some(&e.stem), &params, &mut |f, t| {
            progress.frame(f, t)
        });
        match result {
            Ok(ann) => {
                let s = write_video(out_dir, e, &settings, &ann)?;
                frames_now += s.counts.frames;
                totals.add(&s.counts);
                progress.done(&format!(
                    "{}: {} frames, {} tracks kept, {} samples",
                    e.stem, s.counts.frames, s.counts.tracks_kept, s.counts.samples
                ));
            }
            Err(err) => {
                write_failure(out_dir, e, &settings, &err)?;
                failed.push(e);
                progress.done(&format!("{}: FAILED: {err}", e.listed));
            }
        }
    }
    progress.finish();
    let combined = if shard.count == 1 {
        Some(combine(out_dir, &entries)?)
    } else {
        None
    };
    let secs = start.elapsed().as_secs_f64();
    eprintln!(
        "annotate: {} videos ({} annotated now, {already} already done, {} failed): {} frames ({} tracked), \
         {} detections, {} tracks, {} kept ({} boxes), {} samples; {secs:.1} s, {:.1} frames/s{}",
        mine.len(),
        todo.len() - failed.len(),
        failed.len(),
        totals.frames,
        totals.tracked_frames,
        totals.detections,
        totals.tracks,
        totals.tracks_kept,
        totals.boxes_kept,
        totals.samples,
        frames_now as f64 / secs.max(1e-9),
        match combined {
            Some(_) => format!("; wrote {}", out_dir.join("summary.json").display()),
            None => String::new(),
        }
    );
    failures(
        &failed.iter().map(|e| e.listed.as_str()).collect::<Vec<_>>(),
        out_dir,
    )
}

fn failures(failed: &[&str], dir: &Path) -> Result<()> {
    if failed.is_empty() {
        return Ok(());
    }
    let shown: Vec<&str> = failed.iter().take(10).copied().collect();
    Err(Error::Invalid(format!(
        "annotate: {} video(s) failed (see {}/<stem>.failed.json): {}{}",
        failed.len(),
        dir.display(),
        shown.join(", "),
        if failed.len() > shown.len() {
            ", ..."
        } else {
            ""
        }
    )))
}

fn run_merge(m: MergeArgs) -> Result<()> {
    let entries = read_video_list(&m.videos)?;
    let s: BatchSummary = merge(&m.inputs, &m.output, &entries)?;
    eprintln!(
        "merge: {} videos ({} done, {} failed): {} frames, {} detections, {} tracks kept, {} samples -> {}",
        s.videos,
        s.done,
        s.failed.len(),
        s.totals.frames,
        s.totals.detections,
        s.totals.tracks_kept,
        s.totals.samples,
        m.output.display()
    );
    let failed: Vec<&str> = s.failed.iter().map(|f| f.video.as_str()).collect();
    failures(&failed, &m.output)
}

/// The batch's progress on stderr through `data::progress`: a bar over the
/// videos on a terminal, periodic plain lines otherwise.
struct BatchBar {
    state: BatchProgress,
    out: Progress,
    start: Instant,
}

impl BatchBar {
    fn new(total: usize) -> Self {
        BatchBar {
            state: BatchProgress::new(total),
            out: Progress::new(Some(total as u64)),
            start: Instant::now(),
        }
    }

    fn start(&mut self, name: &str) {
        self.state.start(name);
        self.draw();
    }

    fn frame(&mut self, frames: u64, total: Option<u64>) {
        self.state.frame(frames, total);
        self.draw();
    }

    fn draw(&mut self) {
        let (state, elapsed) = (&self.state, self.start.elapsed().as_secs_f64());
        self.out.update(state.done as u64, || state.status(elapsed));
    }

    /// One video finished (or failed): its line, then the bar.
    fn done(&mut self, line: &str) {
        self.state.finish_video();
        self.out.println(line);
        self.draw();
    }

    fn finish(&mut self) {
        self.out.finish();
    }
}
