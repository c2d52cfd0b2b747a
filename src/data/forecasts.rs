//! The forecasts CSV that `dtp forecast` and `dtp demo` write.

use crate::trajectory::Forecast;

/// The forecasts CSV: one row per pedestrian per step.
pub fn forecasts_csv(forecasts: &[Forecast]) -> String {
    let mut s = String::from("step,id,x,y");
    for m in ["dtp", "cv", "ca", "fpl"] {
        for k in 1..=15 {
            s.push_str(&format!(",{m}_x{k},{m}_y{k}"));
        }
    }
    s.push('\n');
    for f in forecasts {
        let now = f.past[f.past.len() - 1];
        s.push_str(&format!("{},{},{:.3},{:.3}", f.step, f.id, now.x, now.y));
        // A method without a forecast for this row leaves its columns empty.
        for pts in [f.dtp.as_ref(), Some(&f.cv), Some(&f.ca), f.fpl.as_ref()] {
            match pts {
                Some(p) => p
                    .iter()
                    .for_each(|q| s.push_str(&format!(",{:.3},{:.3}", q.x, q.y))),
                None => (0..15).for_each(|_| s.push_str(",,")),
            }
        }
        s.push('\n');
    }
    s
}
