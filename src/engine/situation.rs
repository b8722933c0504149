//! What a robot reports when it asks for an action: the grid as the team
//! sees it now (`#` still to be searched, `.` searched or clear), every
//! agent's position, which agent asks, and its last move. Parsed and checked
//! here, against the policy's experiment, so that the service's Act and a
//! robot running the policy on board read a situation by the same rules.
//!
//! The grid's characters follow [`Map::from_rows`]'s text form, but a
//! situation is not a map: mid-episode a grid may have no target left, and
//! its size is bounded by the caller (the sensor table grows as side^4).

use super::map::{Map, MapError};
use super::policy::OUTPUTS;
use super::sensor::{CLEAR_VALUE, ObserveOthers, Sensor, TARGET_VALUE};
use super::spec::{Experiment, MAX_AGENTS};

/// A situation refused: the field at fault and a message naming the rule.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error("{message}")]
pub struct SituationError {
    pub field: &'static str,
    pub message: String,
}

fn refuse(field: &'static str, message: String) -> SituationError {
    SituationError { field, message }
}

/// A checked situation, ready for [`Situation::observe`].
#[derive(Clone, Debug, PartialEq)]
pub struct Situation {
    pub width: usize,
    pub height: usize,
    /// Cell values row-major: [`TARGET_VALUE`] or [`CLEAR_VALUE`].
    pub values: Vec<f64>,
    /// Each agent's cell, row-major.
    pub cells: Vec<usize>,
    pub agent: usize,
    pub last_move: Option<usize>,
}

impl Situation {
    /// Checks a robot's report against the policy's experiment `exp`, with
    /// grids of at most `max_side` x `max_side`.
    pub fn parse(
        exp: &Experiment,
        rows: &[String],
        positions: &[(usize, usize)],
        agent: usize,
        last_move: Option<u32>,
        max_side: usize,
    ) -> Result<Situation, SituationError> {
        let (width, height, targets) = Map::cells_from_rows(rows).map_err(|e| grid_error(e, max_side))?;
        if width > max_side || height > max_side {
            return Err(too_large(max_side, width, height));
        }
        let agents = positions.len();
        if agents > MAX_AGENTS {
            return Err(refuse("positions", format!("positions: at most {MAX_AGENTS} agents (got {agents})")));
        }
        if agents == 0 {
            return Err(refuse("positions", "positions: give every agent's (x, y), the asking agent included".into()));
        }
        if exp.observe_others == ObserveOthers::Relative && agents != exp.agents {
            return Err(refuse(
                "positions",
                format!(
                    "positions: this policy observes others by relative position and was trained for {} agents (got {agents})",
                    exp.agents
                ),
            ));
        }
        if agent >= agents {
            return Err(refuse("agent", format!("agent: must index positions (0..{agents}, got {agent})")));
        }
        let last_move = match last_move {
            Some(u) if u as usize >= OUTPUTS => {
                return Err(refuse(
                    "last_move",
                    format!("last_move: must be an action index 0 (up) to 3 (right), or absent (got {u})"),
                ));
            }
            u => u.map(|u| u as usize),
        };
        let mut cells = Vec::with_capacity(agents);
        for (i, &(x, y)) in positions.iter().enumerate() {
            if x >= width || y >= height {
                return Err(refuse(
                    "positions",
                    format!("positions[{i}]: ({x}, {y}) is outside the {width}x{height} grid"),
                ));
            }
            cells.push(y * width + x);
        }
        let values = targets.iter().map(|&t| if t { TARGET_VALUE } else { CLEAR_VALUE }).collect();
        Ok(Situation { width, height, values, cells, agent, last_move })
    }

    /// The asking agent's observation through `sensor` (built for this
    /// grid's size and the policy's layout), written into `x`.
    pub fn observe(&self, sensor: &Sensor, x: &mut [f64]) {
        sensor.observe(&self.values, &self.cells, self.agent, self.last_move, x);
    }
}

fn too_large(max_side: usize, width: usize, height: usize) -> SituationError {
    refuse(
        "rows",
        format!("rows: the grid must be 1x1 to {max_side}x{max_side} (--act-max-side; got {width}x{height})"),
    )
}

fn grid_error(e: MapError, max_side: usize) -> SituationError {
    match e {
        MapError::Empty => too_large(max_side, 0, 0),
        MapError::RaggedRow { line, expected, found } => {
            refuse("rows", format!("rows: row {} has {found} cells, row 0 has {expected}", line - 1))
        }
        MapError::BadCharacter { line, column, found } => {
            refuse("rows", format!("rows: row {}, column {}: {found:?} is neither '#' nor '.'", line - 1, column - 1))
        }
        other => refuse("rows", format!("rows: {other}")),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn exp() -> Experiment {
        Experiment::from_json(r#"{"name": "t", "map": "thesis-3x3"}"#).unwrap_or_else(|e| panic!("{e}"))
    }

    fn parse(rows: &[&str], positions: &[(usize, usize)]) -> Result<Situation, SituationError> {
        let rows: Vec<String> = rows.iter().map(|r| r.to_string()).collect();
        Situation::parse(&exp(), &rows, positions, 0, None, 4)
    }

    #[test]
    fn a_grid_with_no_target_left_is_a_situation() {
        let s = parse(&["..", ".."], &[(1, 0)]).map_err(|e| e.message);
        assert_eq!(s.map(|s| (s.width, s.height, s.cells)), Ok((2, 2, vec![1])));
    }

    #[test]
    fn refusals_name_the_field_and_the_rule() {
        let field = |rows: &[&str], pos: &[(usize, usize)]| parse(rows, pos).err().map(|e| (e.field, e.message));
        assert_eq!(field(&["#.", "."], &[(0, 0)]), Some(("rows", "rows: row 1 has 1 cells, row 0 has 2".to_string())));
        assert_eq!(
            field(&["#x"], &[(0, 0)]),
            Some(("rows", "rows: row 0, column 1: 'x' is neither '#' nor '.'".to_string()))
        );
        assert_eq!(
            field(&["#....."], &[(0, 0)]),
            Some(("rows", "rows: the grid must be 1x1 to 4x4 (--act-max-side; got 6x1)".to_string()))
        );
        assert_eq!(field(&["#."], &[(2, 0)]).map(|f| f.0), Some("positions"));
        assert_eq!(field(&["#."], &[]).map(|f| f.0), Some("positions"));
    }
}
