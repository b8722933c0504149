//! Plain-text tables laid out like the thesis's.

use std::fmt::Write;

use crate::engine::experiment::Report;
use crate::studies::reproduce::ReproducedRow;

fn pct(v: Option<f64>) -> String {
    v.map_or("-".into(), |p| format!("{p:.1}"))
}

pub fn report(r: &Report) -> String {
    let s = &r.summary;
    let mut out = String::new();
    let _ = writeln!(out, "{}", r.experiment.label());
    if let Some(o) = r.optimal_average_steps {
        let _ = write!(out, "optimal single-agent steps {o:.4}");
    }
    if let Some(o) = r.optimal_two_agent_average_steps {
        let _ = write!(out, ", optimal two-agent steps {o:.4}");
    }
    let _ = writeln!(out);
    let label = if r.experiment.agents == 1 { "% from opt" } else { "% of single" };
    let _ = writeln!(
        out,
        "{:>9} {:>11} {:>7} {:>9} {:>4} {:>9} {:>12} {:>9}",
        "s(theta)", label, "sigma", "eta_beta", "bad", "updates", "steps learn", "greedy s"
    );
    let percent = if r.experiment.agents == 1 { s.percent_from_optimal } else { s.percent_of_single_agent };
    let _ = writeln!(
        out,
        "{:>9.4} {:>11} {:>7.2} {:>9.4} {:>4} {:>9.0} {:>12.0} {:>9.4}",
        s.mean_steps,
        pct(percent),
        s.std_steps,
        s.mean_discounted_return,
        s.bad_runs,
        s.mean_policy_updates,
        s.mean_steps_during_learning,
        s.greedy_mean_steps
    );
    if let Some(p) = s.percent_of_two_agent_optimum {
        let _ = writeln!(out, "{p:.1} % of the exact two-agent optimum");
    }
    if let Some(h) = &s.held_out {
        let seen = if h.evaluation_map_trained_on { " (this map is a training map)" } else { " (not trained on)" };
        let _ = writeln!(out, "the rows above are on the experiment's map{seen}");
        let _ = writeln!(
            out,
            "held-out maps: {}, mean s {:.3}, {} with an exact optimum: s / optimum mean {} %, p10 {} %, median {} %, p90 {} %, worst {} %, capped episodes {}",
            h.maps,
            h.mean_steps,
            h.maps_with_optimum,
            pct(h.mean_percent_of_optimum),
            pct(h.percent_of_optimum_p10),
            pct(h.percent_of_optimum_p50),
            pct(h.percent_of_optimum_p90),
            pct(h.percent_of_optimum_worst),
            h.capped_episodes
        );
        let _ = writeln!(
            out,
            "on the same maps (every start tuple up to 4 096, else 500 sampled): greedy oracle {} % and lawnmower {} % of the optimum; the policy {:.1} % of the greedy oracle (worst map {:.1} %)",
            pct(h.greedy_oracle_mean_percent_of_optimum),
            pct(h.lawnmower_mean_percent_of_optimum),
            h.mean_percent_of_greedy_oracle,
            h.percent_of_greedy_oracle_worst
        );
        let _ = writeln!(
            out,
            "mean steps over the maps: policy {:.3}, greedy oracle {:.3}, lawnmower {:.3}, lower bound {}; the policy {:.1} % of the lawnmower, no better on {} map(s)",
            h.mean_steps,
            h.greedy_oracle_mean_steps,
            h.lawnmower_mean_steps,
            h.lower_bound_mean_steps.map_or("-".to_string(), |b| format!("{b:.3}")),
            h.mean_percent_of_lawnmower,
            h.maps_not_better_than_lawnmower
        );
    }
    let _ = writeln!(out, "\nrun  seed        s(theta)  sigma  capped  bad  updates  stop               params sha256");
    for run in &r.runs {
        let _ = writeln!(
            out,
            "{:>3}  {:<10} {:>9.4} {:>6.2} {:>7} {:>4} {:>8}  {:<18} {}",
            run.index,
            run.seed,
            run.mean_steps,
            run.std_steps,
            run.capped_episodes,
            if run.bad { "yes" } else { "" },
            run.policy_updates,
            format!("{:?}", run.stop_reason),
            &run.parameters_sha256[..16]
        );
    }
    let _ = writeln!(out, "\nwall time {:.1} s", r.wall_seconds);
    out
}

pub fn reproduction(rows: &[ReproducedRow]) -> String {
    let mut out = String::new();
    for table in ["5.1", "5.2"] {
        let two = table == "5.2";
        let _ = writeln!(
            out,
            "\nTable {table} ({}) — ours | thesis",
            if two { "two agents, % of single agent" } else { "one agent, % from optimal" }
        );
        let _ = writeln!(
            out,
            "{:<26} {:<11} {:>17} {:>13} {:>11} {:>15} {:>7} {:>13} {:>21}",
            "experiment", "map", "s(theta)", "%", "sigma", "eta_beta", "bad", "updates", "steps during learning"
        );
        for r in rows.iter().filter(|r| r.table == table) {
            let (o, t) = (&r.ours, &r.thesis);
            let ours_pct = if two { o.percent_of_single_agent } else { o.percent_from_optimal };
            let eta = match t.mean_discounted_return {
                Some(e) => format!("{:.3}|{e:.3}", o.mean_discounted_return),
                None => format!("{:.3}|-", o.mean_discounted_return),
            };
            let steps = match t.steps_during_learning {
                Some(s) => format!("{:.2}M|{:.2}M", o.mean_steps_during_learning / 1e6, s / 1e6),
                None => format!("{:.2}M|-", o.mean_steps_during_learning / 1e6),
            };
            let _ = writeln!(
                out,
                "{:<26} {:<11} {:>17} {:>13} {:>11} {:>15} {:>7} {:>13} {:>21}",
                r.experiment,
                r.map,
                format!("{:.4}|{:.4}", o.mean_steps, t.mean_steps),
                format!("{}|{}", pct(ours_pct), t.percent),
                format!("{:.2}|{:.2}", o.std_steps, t.std_steps),
                eta,
                format!("{}/{}|{}", o.bad_runs, o.runs, t.bad_runs),
                format!("{:.0}|{:.0}", o.mean_policy_updates, t.policy_updates),
                steps
            );
        }
    }
    out
}

/// `sweep reproduce --beyond`: the thesis's best row and sweep's recommended
/// one per map and team size, then the generalisation table.
pub fn beyond(report: &crate::studies::beyond::BeyondReport) -> String {
    let mut out = String::new();
    if !report.rows.is_empty() {
        recommended(&mut out, report);
    }
    if !report.team_specialists.is_empty() {
        let _ = writeln!(out, "\nThe {} policy trained for each team size alone:", report.generalisation_map);
        let _ = writeln!(
            out,
            "{:>6} {:>9} {:>6} {:>5} {:>10} {:>8}  spec",
            "robots", "s(theta)", "runs", "bad", "steps", "wall s"
        );
        for s in &report.team_specialists {
            let _ = writeln!(
                out,
                "{:>6} {:>9.4} {:>6} {:>5} {:>9.2}M {:>8.0}  {}",
                s.agents,
                s.mean_steps,
                s.runs,
                s.bad_runs,
                s.mean_steps_during_learning / 1e6,
                s.wall_seconds,
                s.name
            );
        }
    }
    for set in &report.generalisation {
        let _ = writeln!(
            out,
            "\n{}: the {} policy trained with {:?} robots ({} runs, {} bad, {:.2}M steps during learning, {:.0} s), with other team sizes:",
            set.name,
            report.generalisation_map,
            set.trained_with,
            set.runs,
            set.bad_runs,
            set.mean_steps_during_learning / 1e6,
            set.wall_seconds
        );
        out.push_str(&team_sizes(&set.rows));
    }
    unseen(&mut out, &report.unseen);
    fields(&mut out, &report.fields);
    out
}

/// One policy's mean steps per team size, against the exact one-robot optimum.
pub fn team_sizes(rows: &[crate::studies::beyond::GeneraliseRow]) -> String {
    let mut out =
        format!("{:>6} {:>9} {:>15} {:>8} {:>15}\n", "robots", "s(theta)", "% of single", "capped", "% of specialist");
    for g in rows {
        let specialist = g.percent_of_specialist.map_or_else(|| "-".to_string(), |p| format!("{p:.1}"));
        let _ = writeln!(
            out,
            "{:>6} {:>9.4} {:>15.1} {:>8} {:>15}",
            g.agents, g.mean_steps, g.percent_of_single_agent, g.capped_episodes, specialist
        );
    }
    out
}

/// The thesis's best rows beside sweep's specs.
fn recommended(out: &mut String, report: &crate::studies::beyond::BeyondReport) {
    let _ = writeln!(
        out,
        "{:<11} {:>6} {:<26} {:>8} {:>8} {:>9} {:>7} {:>8} {:>10} {:>8}",
        "map", "robots", "row", "s(theta)", "%", "% 2-opt", "bad", "updates", "steps", "wall s"
    );
    let mut previous: Option<(&str, usize)> = None;
    for r in &report.rows {
        let two = r.agents > 1;
        let (o, t) = (&r.ours, &r.thesis);
        let ours_pct = if two { o.percent_of_single_agent } else { o.percent_from_optimal };
        if previous != Some((r.map, r.agents)) {
            let thesis_steps = t.steps_during_learning.map_or("-".into(), |s| format!("{:.2}M", s / 1e6));
            let _ = writeln!(
                out,
                "{:<11} {:>6} {:<26} {:>8.4} {:>8} {:>9} {:>7} {:>8.0} {:>10} {:>8}",
                r.map,
                r.agents,
                format!("thesis: {}", r.thesis_variant),
                t.mean_steps,
                format!("{:.1}", t.percent),
                "-",
                t.bad_runs,
                t.policy_updates,
                thesis_steps,
                "-"
            );
            previous = Some((r.map, r.agents));
        }
        let _ = writeln!(
            out,
            "{:<11} {:>6} {:<26} {:>8.4} {:>8} {:>9} {:>7} {:>8.0} {:>10} {:>8.1}",
            "",
            "",
            r.label,
            o.mean_steps,
            pct(ours_pct),
            pct(o.percent_of_two_agent_optimum),
            format!("{}/{}", o.bad_runs, o.runs),
            o.mean_policy_updates,
            format!("{:.2}M", o.mean_steps_during_learning / 1e6),
            r.wall_seconds
        );
    }
    let _ = writeln!(
        out,
        "\n% is from optimal for one robot and of the optimal single robot's steps for two; \
         % 2-opt is of the exact two-robot optimum."
    );
}

/// One policy per bigger field, with each team size, against the baselines.
fn fields(out: &mut String, rows: &[crate::studies::fields::FieldRow]) {
    if rows.is_empty() {
        return;
    }
    let _ = writeln!(
        out,
        "\nBigger fields: one policy per field size trained with teams of {:?} on generated maps, \
         on maps never trained on (mean steps over the maps):",
        rows[0].trained_with
    );
    let _ = writeln!(
        out,
        "{:>6} {:>6} {:>5} {:>9} {:>8} {:>5} {:>8} {:>8} {:>8} {:>8} {:>9} {:>7} {:>8} {:>7} {:>7}",
        "field",
        "robots",
        "bad",
        "learn",
        "wall s",
        "maps",
        "policy",
        "oracle",
        "mower",
        "bound",
        "% oracle",
        "worst",
        "% mower",
        "≥mower",
        "capped"
    );
    for r in rows {
        let Some(h) = &r.held_out else { continue };
        let _ = writeln!(
            out,
            "{:>6} {:>6} {:>5} {:>9} {:>8.0} {:>5} {:>8.2} {:>8.2} {:>8.2} {:>8} {:>9.1} {:>7.1} {:>8.1} {:>7} {:>7}",
            format!("{}x{}", r.width, r.height),
            r.agents,
            format!("{}/{}", r.bad_runs, r.runs),
            format!("{:.2}M", r.mean_steps_during_learning / 1e6),
            r.training_wall_seconds + r.evaluation_wall_seconds,
            h.maps,
            h.mean_steps,
            h.greedy_oracle_mean_steps,
            h.lawnmower_mean_steps,
            h.lower_bound_mean_steps.map_or("-".into(), |b| format!("{b:.2}")),
            h.mean_percent_of_greedy_oracle,
            h.percent_of_greedy_oracle_worst,
            h.mean_percent_of_lawnmower,
            h.maps_not_better_than_lawnmower,
            h.capped_episodes
        );
    }
    let _ = writeln!(
        out,
        "oracle: the greedy oracle (knows the map); mower: the lawnmower sweep; bound: the team's lower bound \
         (minimum spanning tree / robots); all on the same maps, from every start tuple up to 4 096, else 500 sampled ones. \
         % oracle and % mower: mean over maps of the policy's steps / the baseline's; worst: the worst map's % oracle; \
         ≥mower: maps where the policy is no better than the lawnmower; wall s: training plus this row's evaluation."
    );
}

/// The policies trained on generated maps, on maps they never saw.
fn unseen(out: &mut String, rows: &[crate::studies::unseen::UnseenRow]) {
    let Some(d) = rows.first().and_then(|r| r.spec.map_distribution) else { return };
    let _ = writeln!(
        out,
        "\nTrained on {} generated {}x{} maps ({} blobs, radius up to {}), on maps never trained on \
         (% of each map's exact optimum for the team, 100 = optimal):",
        d.training_maps, d.width, d.height, d.blobs, d.blob_radius
    );
    let mut header = format!(
        "{:>6} {:>5} {:>9} {:>8} {:>8} {:>7} {:>7} {:>7} {:>7} {:>7} {:>7} {:>7} {:>7}",
        "robots",
        "bad",
        "learn",
        "wall s",
        "held-out",
        "mean %",
        "p10",
        "median",
        "p90",
        "worst",
        "capped",
        "oracle",
        "mower"
    );
    for m in rows[0].thesis_maps.iter().map(|m| m.map) {
        let _ = write!(header, " {m:>11}");
    }
    let _ = writeln!(out, "{header}");
    for r in rows {
        let h = r.held_out.as_ref();
        let q = |f: fn(&crate::engine::distribution::HeldOutSummary) -> Option<f64>| pct(h.and_then(f));
        let _ = write!(
            out,
            "{:>6} {:>5} {:>9} {:>8.0} {:>8} {:>7} {:>7} {:>7} {:>7} {:>7} {:>7} {:>7} {:>7}",
            r.agents,
            format!("{}/{}", r.bad_runs, r.runs),
            format!("{:.2}M", r.mean_steps_during_learning / 1e6),
            r.wall_seconds,
            h.map_or("-".into(), |h| format!("{}/{}", h.maps_with_optimum, h.maps)),
            q(|h| h.mean_percent_of_optimum),
            q(|h| h.percent_of_optimum_p10),
            q(|h| h.percent_of_optimum_p50),
            q(|h| h.percent_of_optimum_p90),
            q(|h| h.percent_of_optimum_worst),
            h.map_or(0, |h| h.capped_episodes),
            q(|h| h.greedy_oracle_mean_percent_of_optimum),
            q(|h| h.lawnmower_mean_percent_of_optimum)
        );
        for m in &r.thesis_maps {
            let _ = write!(out, " {:>11}", pct(m.percent_of_optimum));
        }
        let _ = writeln!(out);
    }
    let _ = writeln!(
        out,
        "held-out: maps with an exact optimum / maps; the quantiles are over those maps, each the mean of the counted runs; \
         oracle and mower: the greedy oracle and the lawnmower on the same maps, from every start tuple up to 4 096, else 500 sampled ones."
    );
}

/// A sweep trained locally: one row per child.
pub fn sweep(children: &[crate::engine::variants::Child], reports: &[Report]) -> String {
    let mut out = String::new();
    let _ = writeln!(
        out,
        "{:<48} {:>9} {:>8} {:>7} {:>8} {:>12} {:>8}",
        "child", "s(theta)", "%", "bad", "updates", "steps learn", "wall s"
    );
    for (c, r) in children.iter().zip(reports) {
        let s = &r.summary;
        let p = s.percent_from_optimal.or(s.percent_of_single_agent).or(s.percent_above_lower_bound);
        let _ = writeln!(
            out,
            "{:<48} {:>9.4} {:>8} {:>7} {:>8.0} {:>12.0} {:>8.1}",
            c.label,
            s.mean_steps,
            pct(p),
            format!("{}/{}", s.bad_runs, s.runs),
            s.mean_policy_updates,
            s.mean_steps_during_learning,
            r.wall_seconds
        );
    }
    out
}
