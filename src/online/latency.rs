//! Per-frame latency: from the frame's arrival (the decode thread has it)
//! to its forecasts written, by stage, summed up as median, p95 and max.

/// Seconds one frame spent in each stage after it arrived.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct FrameTiming {
    /// Waiting for the main thread (the frame before was still at work).
    pub wait: f64,
    /// The detector.
    pub detect: f64,
    /// DeepSORT and the post-filter.
    pub track: f64,
    /// The 1280x720 working frame (only with DTP).
    pub resize: f64,
    /// Optical flow into the frame (device work waited for).
    pub flow: f64,
    /// Crops, ResNet-18, CV and CA.
    pub forecast: f64,
    /// JSON lines and the render queue.
    pub output: f64,
}

impl FrameTiming {
    /// The stages in the order they happen, with their names.
    fn stages(&self) -> [(&'static str, f64); 7] {
        [
            ("wait", self.wait),
            ("detect", self.detect),
            ("track", self.track),
            ("resize", self.resize),
            ("flow", self.flow),
            ("forecast", self.forecast),
            ("output", self.output),
        ]
    }

    pub fn total(&self) -> f64 {
        self.stages().iter().map(|(_, s)| s).sum()
    }
}

/// One frame's times: `decode` came before its arrival (reading, for a
/// live source waiting, decoding, converting to RGB); `stages` after.
#[derive(Clone, Copy, Debug, Default)]
pub struct FrameLatency {
    pub decode: f64,
    pub stages: FrameTiming,
}

/// Median, p95 and max of one stage, in seconds.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Spread {
    pub median: f64,
    pub p95: f64,
    pub max: f64,
}

/// Nearest-rank percentiles: `p` of the values are at or below it.
fn spread(mut v: Vec<f64>) -> Spread {
    if v.is_empty() {
        return Spread {
            median: 0.0,
            p95: 0.0,
            max: 0.0,
        };
    }
    v.sort_by(f64::total_cmp);
    let rank = |p: f64| v[((p * v.len() as f64).ceil() as usize).clamp(1, v.len()) - 1];
    Spread {
        median: rank(0.5),
        p95: rank(0.95),
        max: v[v.len() - 1],
    }
}

/// The frames of a run that were forecast.
#[derive(Clone, Debug, Default)]
pub struct LatencyReport {
    pub frames: Vec<FrameLatency>,
}

impl LatencyReport {
    pub fn add(&mut self, f: FrameLatency) {
        self.frames.push(f);
    }

    /// Arrival to forecasts, all stages.
    pub fn total(&self) -> Spread {
        spread(self.frames.iter().map(|f| f.stages.total()).collect())
    }

    /// Each stage, then `total`, then `decode` (before arrival).
    pub fn rows(&self) -> Vec<(&'static str, Spread)> {
        let names = FrameTiming::default().stages().map(|(n, _)| n);
        let mut rows: Vec<(&'static str, Spread)> = names
            .iter()
            .enumerate()
            .map(|(i, &n)| {
                (
                    n,
                    spread(self.frames.iter().map(|f| f.stages.stages()[i].1).collect()),
                )
            })
            .collect();
        rows.push(("total", self.total()));
        rows.push((
            "decode",
            spread(self.frames.iter().map(|f| f.decode).collect()),
        ));
        rows
    }

    /// The table `dtp forecast` prints, in milliseconds. `read_ahead`: the
    /// source is a file, decoded ahead of the work, so `wait` is its queue.
    pub fn table(&self, read_ahead: bool) -> String {
        let mut s = format!(
            "latency of {} forecast frames, arrival to forecasts (ms):\n  {:<10} {:>9} {:>9} {:>9}\n",
            self.frames.len(),
            "stage",
            "median",
            "p95",
            "max"
        );
        for (name, sp) in self.rows() {
            let label = match name {
                "decode" => "(decode)",
                n => n,
            };
            s.push_str(&format!(
                "  {label:<10} {:>9.1} {:>9.1} {:>9.1}\n",
                sp.median * 1e3,
                sp.p95 * 1e3,
                sp.max * 1e3
            ));
        }
        s.push_str("  (decode is before arrival: reading, waiting for a live source, decoding)\n");
        if read_ahead {
            s.push_str(
                "  (a file is decoded ahead of the work: `wait` is its queue, not a live delay)\n",
            );
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_rank_percentiles() {
        let s = spread((1..=100).map(f64::from).collect());
        assert_eq!(
            s,
            Spread {
                median: 50.0,
                p95: 95.0,
                max: 100.0
            }
        );
        let one = spread(vec![3.0]);
        assert_eq!((one.median, one.p95, one.max), (3.0, 3.0, 3.0));
        assert_eq!(spread(Vec::new()).max, 0.0);
    }

    #[test]
    fn the_total_sums_the_stages_and_the_table_names_them() {
        let mut r = LatencyReport::default();
        for i in 0..3 {
            r.add(FrameLatency {
                decode: 0.5,
                stages: FrameTiming {
                    wait: 0.001 * i as f64,
                    detect: 0.010,
                    track: 0.002,
                    flow: 0.020,
                    forecast: 0.005,
                    ..FrameTiming::default()
                },
            });
        }
        let t = r.total();
        assert!((t.max - 0.039).abs() < 1e-12, "{t:?}");
        assert!((t.median - 0.038).abs() < 1e-12, "{t:?}");
        let table = r.table(false);
        for stage in [
            "wait", "detect", "track", "flow", "forecast", "total", "(decode)",
        ] {
            assert!(table.contains(stage), "{table}");
        }
        assert!(table.contains("500.0"), "{table}");
    }
}
