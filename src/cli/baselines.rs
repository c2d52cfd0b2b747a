//! `dtp baselines`: the CV and CA baselines on JAAD with the paper's metrics.

use serde::Serialize;

use super::protocol::ProtocolArgs;
use crate::cli::Global;
use crate::data::splits::Split;
use crate::error::Result;
use crate::train::score::Score;
use crate::trajectory::predictors::{constant_acceleration, constant_velocity};
use crate::trajectory::{CaParams, CaVelocity, Metrics, MetricsAccumulator, Sample, FUTURE};

#[derive(clap::Args, Debug)]
pub struct Args {
    #[command(flatten)]
    pub protocol: ProtocolArgs,

    /// Videos to evaluate on: train 1-249, test 250-346, val (a fold's
    /// validation videos, needs --fold), all.
    #[arg(long, value_enum, default_value = "test")]
    pub split: Split,

    /// CA velocity: `mean` (the default, SPEC.md's and the paper's) uses the
    /// plain mean of the 9 differences; `last` moves it to the last step
    /// (exact for constant acceleration, worse on JAAD: DE@15 71.18 against
    /// 52.75 on the test split).
    #[arg(long, value_enum, default_value = "mean")]
    pub ca_velocity: CaVelocityArg,

    /// Also give MSE and DE at every step 1..=15.
    #[arg(long)]
    pub per_step: bool,

    /// Print JSON instead of a table.
    #[arg(long)]
    pub json: bool,
}

#[derive(Clone, Copy, Debug, clap::ValueEnum)]
pub enum CaVelocityArg {
    Last,
    Mean,
}

/// One method's line of the metrics table (shared with `dtp eval`).
#[derive(Serialize)]
pub(crate) struct Row {
    method: String,
    samples: u64,
    mse: f64,
    de5: f64,
    de10: f64,
    de15: f64,
    #[serde(skip_serializing_if = "Option::is_none")]
    mse_per_step: Option<[f64; FUTURE]>,
    #[serde(skip_serializing_if = "Option::is_none")]
    de_per_step: Option<[f64; FUTURE]>,
}

impl Row {
    pub(crate) fn new(method: &'static str, m: &Metrics, per_step: bool) -> Row {
        Row {
            mse_per_step: per_step.then_some(m.mse_per_step),
            de_per_step: per_step.then_some(m.de_per_step),
            ..Row::from(&Score::new(method, m))
        }
    }
}

impl From<&Score> for Row {
    fn from(s: &Score) -> Row {
        Row {
            method: s.method.clone(),
            samples: s.samples,
            mse: s.mse,
            de5: s.de5,
            de10: s.de10,
            de15: s.de15,
            mse_per_step: None,
            de_per_step: None,
        }
    }
}

/// The table `dtp baselines` and `dtp eval` print: samples, MSE, DE@5/10/15.
pub(crate) fn print_table(rows: &[Row]) {
    println!(
        "{:<8}{:>9}{:>11}{:>9}{:>9}{:>9}",
        "method", "samples", "MSE", "DE@5", "DE@10", "DE@15"
    );
    for r in rows {
        println!(
            "{:<8}{:>9}{:>11.1}{:>9.2}{:>9.2}{:>9.2}",
            r.method, r.samples, r.mse, r.de5, r.de10, r.de15
        );
    }
}

#[derive(Serialize)]
struct Report {
    split: &'static str,
    #[serde(skip_serializing_if = "Option::is_none")]
    fold: Option<u8>,
    videos: usize,
    tracks: usize,
    rows: Vec<Row>,
}

fn evaluate(samples: &[Sample], predict: impl Fn(&Sample) -> [glam::Vec2; FUTURE]) -> Metrics {
    let mut acc = MetricsAccumulator::new();
    for s in samples {
        acc.add(&predict(s), &s.future);
    }
    acc.finish()
}

pub fn run(args: Args, _global: &Global) -> Result<()> {
    let loaded = args.protocol.load(args.split)?;
    let cv = loaded.cv;
    let ca = CaParams {
        velocity: match args.ca_velocity {
            CaVelocityArg::Last => CaVelocity::Last,
            CaVelocityArg::Mean => CaVelocity::Mean,
        },
    };
    let methods: [(&'static str, Metrics); 2] = [
        (
            "CV",
            evaluate(&loaded.samples, |s| constant_velocity(&s.past, &cv)),
        ),
        (
            "CA",
            evaluate(&loaded.samples, |s| constant_acceleration(&s.past, &ca)),
        ),
    ];
    let rows: Vec<Row> = methods
        .into_iter()
        .map(|(method, m)| Row::new(method, &m, args.per_step))
        .collect();
    let report = Report {
        split: args.split.name(),
        fold: loaded.subset.fold(),
        videos: loaded.videos.len(),
        tracks: loaded.tracks,
        rows,
    };
    if args.json {
        let text = serde_json::to_string_pretty(&report)
            .map_err(|e| crate::Error::Invalid(format!("json: {e}")))?;
        println!("{text}");
        return Ok(());
    }
    let fold = report
        .fold
        .map(|k| format!(", fold {k}"))
        .unwrap_or_default();
    let plural = |n: usize, what: &str| format!("{n} {what}{}", if n == 1 { "" } else { "s" });
    println!(
        "JAAD {}{fold} ({}): {}, {} labelled {}; CV K={}, CA velocity {}",
        report.split,
        loaded.subset.describe(),
        plural(report.videos, "video"),
        plural(report.tracks, "track"),
        args.protocol.labels.join(","),
        cv.steps(),
        match args.ca_velocity {
            CaVelocityArg::Last => "last",
            CaVelocityArg::Mean => "mean",
        },
    );
    print_table(&report.rows);
    if args.per_step {
        for r in &report.rows {
            println!("\n{} per step", r.method);
            println!("{:>4}{:>11}{:>9}", "k", "MSE", "DE");
            if let (Some(mse), Some(de)) = (&r.mse_per_step, &r.de_per_step) {
                for k in 0..FUTURE {
                    println!("{:>4}{:>11.1}{:>9.2}", k + 1, mse[k], de[k]);
                }
            }
        }
    }
    if report.rows.iter().any(|r| r.samples == 0) {
        if report.tracks == 0 {
            log::warn!(
                "no samples: no track has the labels {}",
                args.protocol.labels.join(",")
            );
        } else {
            log::warn!("no samples: every track is shorter than 25 kept steps");
        }
    }
    Ok(())
}
