//! The forecasts CSV that `dtp forecast` and `dtp demo` write.

use crate::trajectory::Forecast;

/// The forecasts CSV: one row per pedestrian per step.
pub fn forecasts_csv(forecasts: &[Forecast]) -> String {
    let mut s = String::from("step,id,x,y");
    for m in ["dtp", "cv", "ca"] {
        for k in 1..=15 {
            s.push_str(&format!(",{m}_x{k},{m}_y{k}"));
        }
    }
    s.push('\n');
    for f in forecasts {
        let now = f.past[f.past.len() - 1];
        s.push_str(&format!("{},{},{:.3},{:.3}", f.step, f.id, now.x, now.y));
        match &f.dtp {
            Some(p) => p
                .iter()
                .for_each(|q| s.push_str(&format!(",{:.3},{:.3}", q.x, q.y))),
            None => (0..15).for_each(|_| s.push_str(",,")),
        }
        for pts in [&f.cv, &f.ca] {
            pts.iter()
                .for_each(|q| s.push_str(&format!(",{:.3},{:.3}", q.x, q.y)));
        }
        s.push('\n');
    }
    s
}
