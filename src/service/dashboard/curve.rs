//! Learning curves as inline SVG: the runs' mean with the band of their
//! spread (min to max across runs), drawn from server-side downsampled
//! points so a page never carries more than about `MAX_POINTS`.

use maud::{Markup, html};

use crate::engine::train::CurvePoint;

/// Downsampled points per experiment, over all its runs together.
pub const MAX_POINTS: usize = 1000;

/// Evenly spaced update positions at which the band is sampled.
const BAND_BINS: usize = 200;

pub const WIDTH: f64 = 640.0;
pub const HEIGHT: f64 = 240.0;

/// Points per run so that all runs together stay within `MAX_POINTS`.
pub fn points_per_run(runs: i64) -> usize {
    (MAX_POINTS / runs.max(1) as usize).max(20)
}

/// One sample of the band: update, and the min, mean and max over runs.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BandPoint {
    pub update: f64,
    pub min: f64,
    pub mean: f64,
    pub max: f64,
}

/// Samples every run at evenly spaced updates. A run contributes its latest
/// point at or before each position; a run that stopped early (converged)
/// holds its last value, as its policy does.
pub fn band(runs: &[(usize, Vec<CurvePoint>)], value: impl Fn(&CurvePoint) -> f64) -> Vec<BandPoint> {
    let first = runs.iter().filter_map(|(_, p)| p.first().map(|q| q.update)).min();
    let last = runs.iter().filter_map(|(_, p)| p.last().map(|q| q.update)).max();
    let (Some(first), Some(last)) = (first, last) else { return Vec::new() };
    let bins = if last > first { BAND_BINS } else { 0 };
    let mut cursors = vec![0usize; runs.len()];
    let mut out = Vec::with_capacity(bins + 1);
    for k in 0..=bins {
        let at = if bins == 0 { first as f64 } else { first as f64 + (last - first) as f64 * k as f64 / bins as f64 };
        let (mut min, mut max, mut sum, mut n) = (f64::INFINITY, f64::NEG_INFINITY, 0.0, 0usize);
        for ((_, points), cursor) in runs.iter().zip(cursors.iter_mut()) {
            if points.first().is_none_or(|p| p.update as f64 > at) {
                continue;
            }
            while *cursor + 1 < points.len() && points[*cursor + 1].update as f64 <= at {
                *cursor += 1;
            }
            let v = value(&points[*cursor]);
            min = min.min(v);
            max = max.max(v);
            sum += v;
            n += 1;
        }
        if n > 0 {
            out.push(BandPoint { update: at, min, mean: sum / n as f64, max });
        }
    }
    out
}

/// The band as a shaded polygon and its mean as a line, in SVG units.
/// SVG elements get explicit end tags: in HTML a bare `<polygon>` would
/// stay open and swallow the next shape.
pub fn band_svg(band: &[BandPoint], max_update: f64, y: &dyn Fn(f64) -> f64, colour: &str) -> Markup {
    let x = |u: f64| u / max_update.max(1.0) * WIDTH;
    let upper = band.iter().map(|b| format!("{:.1},{:.1}", x(b.update), y(b.max)));
    let lower = band.iter().rev().map(|b| format!("{:.1},{:.1}", x(b.update), y(b.min)));
    let polygon: Vec<String> = upper.chain(lower).collect();
    let mean: Vec<String> = band.iter().map(|b| format!("{:.1},{:.1}", x(b.update), y(b.mean))).collect();
    html! {
        @if !band.is_empty() {
            polygon.band fill=(colour) fill-opacity="0.18" stroke="none" points=(polygon.join(" ")) {}
            polyline.mean fill="none" stroke=(colour) stroke-width="1.5" points=(mean.join(" ")) {}
        }
    }
}

/// An experiment's curve normalised as in the thesis: 5.1 (one agent:
/// 1 = optimal, 0 = the untrained policy's steps) or 5.2 (several agents:
/// 1 = half the single-agent optimum, 0 = the single-agent optimum).
pub fn experiment_svg(runs: &[(usize, Vec<CurvePoint>)], optimal_single: Option<f64>, agents: usize) -> Markup {
    let Some(opt) = optimal_single else { return html! { p { "(no exact optimum for this map)" } } };
    let first: Vec<f64> = runs.iter().filter_map(|(_, p)| p.first().map(|q| q.mean_steps)).collect();
    if first.is_empty() {
        return html! { p { "(no policy updates yet)" } };
    }
    let start = first.iter().sum::<f64>() / first.len() as f64;
    let norm = move |s: f64| {
        if agents == 1 { (opt - s) / (start - opt).max(1e-9) + 1.0 } else { (0.5 * opt - s) / (0.5 * opt) + 1.0 }
    };
    let y = |v: f64| HEIGHT - (v.clamp(-0.2, 1.1) + 0.2) / 1.3 * HEIGHT;
    let max_update = runs.iter().filter_map(|(_, p)| p.last().map(|q| q.update)).max().unwrap_or(1) as f64;
    let points: usize = runs.iter().map(|(_, p)| p.len()).sum();
    let (top, bottom) =
        if agents == 1 { ("optimal", "untrained") } else { ("½ single-agent optimum", "single-agent optimum") };
    let run_line = |run: &[CurvePoint]| {
        let xy: Vec<String> = run
            .iter()
            .map(|p| format!("{:.1},{:.1}", p.update as f64 / max_update.max(1.0) * WIDTH, y(norm(p.mean_steps))))
            .collect();
        xy.join(" ")
    };
    html! {
        svg #curve-svg data-points=(points) width=(WIDTH) height=(HEIGHT) viewBox={ "0 0 " (WIDTH) " " (HEIGHT) }
            style="background:#fafafa" {
            @for (level, label) in [(0.0, bottom), (1.0, top)] {
                @let at = format!("{:.1}", y(level));
                line x1="0" x2=(WIDTH) y1=(at) y2=(at) stroke="#bbb" stroke-dasharray="4" {}
                text x="4" y=(format!("{:.1}", y(level) - 3.0)) font-size="10" fill="#888" { (level) " = " (label) }
            }
            @for (_, run) in runs {
                polyline.run fill="none" stroke="#3a7" stroke-opacity="0.25" points=(run_line(run)) {}
            }
            (band_svg(&band(runs, |p| norm(p.mean_steps)), max_update, &y, "#3a7"))
            text x=(format!("{:.0}", WIDTH - 4.0)) y=(format!("{:.0}", HEIGHT - 4.0)) font-size="10" fill="#888"
                text-anchor="end" { (max_update) " updates" }
        }
        p {
            "normalised average steps per episode against policy updates: the runs' mean, the band from their min \
             to max, and each run faintly (" (points) " points, downsampled on the server)"
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn point(update: u64, mean_steps: f64) -> CurvePoint {
        CurvePoint {
            update,
            mean_steps,
            mean_reward: 0.0,
            gradient_norm_sq: 0.0,
            steps_during_learning: 0,
            step_size: 0.0,
        }
    }

    #[test]
    fn band_spans_the_runs_and_holds_stopped_runs() {
        let runs =
            vec![(0, vec![point(1, 10.0), point(2, 8.0)]), (1, vec![point(1, 20.0), point(2, 6.0), point(201, 4.0)])];
        let b = band(&runs, |p| p.mean_steps);
        assert_eq!(b.len(), BAND_BINS + 1);
        assert_eq!(b[0], BandPoint { update: 1.0, min: 10.0, mean: 15.0, max: 20.0 });
        // Past update 2 run 0 holds 8.0; at the end run 1 is at 4.0.
        let end = b[BAND_BINS];
        assert_eq!((end.min, end.mean, end.max), (4.0, 6.0, 8.0));
        assert!(b.iter().all(|p| p.min <= p.mean && p.mean <= p.max));
    }

    #[test]
    fn band_of_nothing_is_empty() {
        assert!(band(&[], |p| p.mean_steps).is_empty());
        assert!(band(&[(0, Vec::new())], |p| p.mean_steps).is_empty());
    }

    #[test]
    fn points_per_run_keeps_the_total_bounded() {
        assert_eq!(points_per_run(1), 1000);
        assert_eq!(points_per_run(10) * 10, 1000);
        assert_eq!(points_per_run(0), 1000);
    }
}
