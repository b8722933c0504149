//! Maps: the grid to be searched, its text form and the built-in presets.
//!
//! Text form (SPEC): one row per line, row 0 on top, `#` a target (must be
//! searched), `.` clear. Cells are indexed row-major: `row * width + col`.

use std::fmt;

use serde::{Deserialize, Serialize};

/// The largest side a map may have; keeps a cell index in a `u16` and the
/// sensor tables small.
pub const MAX_SIDE: usize = 64;

/// The presets: the thesis maps of figure 5.1, rebuilt (maps/README.md).
pub const PRESETS: &[(&str, &str)] = &[
    ("thesis-3x3", include_str!("../../maps/thesis-3x3.txt")),
    ("thesis-6x6", include_str!("../../maps/thesis-6x6.txt")),
    ("thesis-8x8", include_str!("../../maps/thesis-8x8.txt")),
];

/// A rectangular grid of target and clear cells.
#[derive(Clone, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct Map {
    width: usize,
    height: usize,
    /// `true` where the cell is a target at the start of every episode.
    targets: Vec<bool>,
}

/// Why a map's text was refused; `line` and `column` count from 1.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum MapError {
    #[error("line {line}, column {column}: unexpected character {found:?} (use '#' for a target, '.' for clear)")]
    BadCharacter { line: usize, column: usize, found: char },
    #[error("line {line}: row has {found} cells but row 1 has {expected} (rows must all be the same length)")]
    RaggedRow { line: usize, expected: usize, found: usize },
    #[error("the map is empty (give at least one row of '#' and '.')")]
    Empty,
    #[error("the map has no target '#' (there would be nothing to search)")]
    NoTarget,
    #[error("the map is {width}x{height}; at most {MAX_SIDE}x{MAX_SIDE} is allowed")]
    TooLarge { width: usize, height: usize },
    #[error("the map is a single cell; at least two cells are needed (an agent would finish before moving)")]
    SingleCell,
}

impl Map {
    /// Parses the text form. Trailing blank lines and `\r` are ignored.
    pub fn parse(text: &str) -> Result<Map, MapError> {
        let rows: Vec<&str> = text.lines().map(|l| l.trim_end_matches('\r')).collect();
        let last = rows.iter().rposition(|r| !r.is_empty()).ok_or(MapError::Empty)?;
        Self::from_rows(&rows[..=last])
    }

    /// Builds a map from its rows (the JSON spec's `{"rows": [...]}` form).
    pub fn from_rows<S: AsRef<str>>(rows: &[S]) -> Result<Map, MapError> {
        let (width, height, targets) = Map::cells_from_rows(rows)?;
        if width > MAX_SIDE || height > MAX_SIDE {
            return Err(MapError::TooLarge { width, height });
        }
        if width * height < 2 {
            return Err(MapError::SingleCell);
        }
        if !targets.iter().any(|&t| t) {
            return Err(MapError::NoTarget);
        }
        Ok(Map { width, height, targets })
    }

    /// The cells of rows in the text form, checked for characters and shape
    /// only: (width, height, target per cell, row-major). [`Map::from_rows`]
    /// adds what makes a map; Act's situations take any grid this accepts.
    pub fn cells_from_rows<S: AsRef<str>>(rows: &[S]) -> Result<(usize, usize, Vec<bool>), MapError> {
        let height = rows.len();
        let width = rows.first().map(|r| r.as_ref().chars().count()).unwrap_or(0);
        if height == 0 || width == 0 {
            return Err(MapError::Empty);
        }
        let mut targets = Vec::with_capacity(width * height);
        for (i, row) in rows.iter().enumerate() {
            let row = row.as_ref();
            let mut n = 0;
            for (j, ch) in row.chars().enumerate() {
                match ch {
                    '#' => targets.push(true),
                    '.' => targets.push(false),
                    found => {
                        return Err(MapError::BadCharacter { line: i + 1, column: j + 1, found });
                    }
                }
                n += 1;
            }
            if n != width {
                return Err(MapError::RaggedRow { line: i + 1, expected: width, found: n });
            }
        }
        Ok((width, height, targets))
    }

    /// A built-in map by name (`thesis-3x3`, `thesis-6x6`, `thesis-8x8`).
    pub fn preset(name: &str) -> Option<Map> {
        PRESETS.iter().find(|(n, _)| *n == name).and_then(|(_, text)| Map::parse(text).ok())
    }

    pub fn width(&self) -> usize {
        self.width
    }
    pub fn height(&self) -> usize {
        self.height
    }
    pub fn cells(&self) -> usize {
        self.width * self.height
    }
    /// Whether cell `index` starts every episode as a target.
    pub fn is_target(&self, index: usize) -> bool {
        self.targets[index]
    }
    pub fn targets(&self) -> &[bool] {
        &self.targets
    }
    pub fn target_count(&self) -> usize {
        self.targets.iter().filter(|&&t| t).count()
    }
    /// Cell indices of the targets, in row-major order.
    pub fn target_cells(&self) -> Vec<usize> {
        (0..self.cells()).filter(|&i| self.targets[i]).collect()
    }
    /// The rows in text form (what `from_rows` accepts).
    pub fn rows(&self) -> Vec<String> {
        self.targets.chunks(self.width).map(|row| row.iter().map(|&t| if t { '#' } else { '.' }).collect()).collect()
    }
    /// (column, row) of a cell index.
    pub fn coords(&self, index: usize) -> (usize, usize) {
        (index % self.width, index / self.width)
    }
}

impl fmt::Display for Map {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        for row in self.rows() {
            writeln!(f, "{row}")?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_parse_with_expected_sizes() {
        let sizes: Vec<(usize, usize, usize)> = PRESETS
            .iter()
            .filter_map(|(n, _)| Map::preset(n))
            .map(|m| (m.width(), m.height(), m.target_count()))
            .collect();
        assert_eq!(sizes, vec![(3, 3, 3), (6, 6, 13), (8, 8, 16)]);
    }

    #[test]
    fn errors_name_line_and_column() {
        assert_eq!(Map::parse("#.\n.x\n"), Err(MapError::BadCharacter { line: 2, column: 2, found: 'x' }));
        assert_eq!(Map::parse("#..\n.#\n"), Err(MapError::RaggedRow { line: 2, expected: 3, found: 2 }));
        assert_eq!(Map::parse("\n\n"), Err(MapError::Empty));
        assert_eq!(Map::parse("...\n..."), Err(MapError::NoTarget));
        assert_eq!(Map::parse("#"), Err(MapError::SingleCell));
        let wide = "#".repeat(65);
        assert_eq!(Map::parse(&wide), Err(MapError::TooLarge { width: 65, height: 1 }));
    }

    #[test]
    fn text_round_trips() {
        let m = Map::preset("thesis-6x6").expect("preset");
        assert_eq!(Map::from_rows(&m.rows()), Ok(m.clone()));
        assert_eq!(Map::parse(&m.to_string()), Ok(m));
    }
}
