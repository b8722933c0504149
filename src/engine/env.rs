//! The search mission as an environment (SPEC "The task" and "Rewards").
//!
//! N agents move simultaneously; one time step is every agent moving once.
//! A move off the grid leaves the agent in place; the cell an agent stands on
//! is searched. The episode ends when no target is left.

use serde::{Deserialize, Serialize};

use super::map::Map;
use super::rng::Rng;
use super::sensor::{CLEAR_VALUE, Cells, TARGET_VALUE, list_targets};

/// Actions in the one order used everywhere (outputs, protos, JSON).
pub const ACTIONS: [&str; 4] = ["up", "left", "down", "right"];

/// Which rewards each agent learns from (thesis 4.5.2, 5.2).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum RewardScheme {
    /// Own rewards; the terminal reward goes to whoever searched last.
    Local,
    /// Every agent receives the sum of all agents' local rewards.
    Global,
    /// Own rewards, and every agent receives the terminal reward.
    Combined,
    /// Difference rewards (Wolpert & Tumer): the team's reward minus what
    /// the team would have got had this agent not moved this step, computed
    /// exactly from the reward function. That is the agent's own move cost,
    /// plus the search reward and (if the episode ends) the terminal reward
    /// when it alone searched a target; a target others searched too would
    /// have been searched anyway.
    Difference,
}

/// The four reward values (all spec fields).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields, default)]
pub struct Rewards {
    /// Every move (replaced by `off_map` for a move off the grid).
    pub step: f64,
    pub off_map: f64,
    /// Searching a target; agents searching one target in one step share it.
    pub search: f64,
    /// The end of the episode.
    pub terminal: f64,
    /// Beyond the thesis: added to each agent that ends a step on the same
    /// cell as another (0 = off, the thesis's).
    pub collision: f64,
}

impl Default for Rewards {
    fn default() -> Self {
        Rewards { step: -0.1, off_map: -1.0, search: 0.8, terminal: 5.0, collision: 0.0 }
    }
}

/// Static description of one environment: map, neighbours, rewards.
#[derive(Clone, Debug)]
pub struct World {
    pub map: Map,
    pub agents: usize,
    pub rewards: Rewards,
    pub scheme: RewardScheme,
    /// `moves[4 * cell + action]` is the destination cell, or `u16::MAX`
    /// when the move would leave the grid.
    moves: Vec<u16>,
}

impl World {
    pub fn new(map: Map, agents: usize, rewards: Rewards, scheme: RewardScheme) -> World {
        let (w, h) = (map.width(), map.height());
        let mut moves = Vec::with_capacity(4 * w * h);
        for cell in 0..w * h {
            let (x, y) = (cell % w, cell / w);
            let up = if y > 0 { cell - w } else { usize::from(u16::MAX) };
            let left = if x > 0 { cell - 1 } else { usize::from(u16::MAX) };
            let down = if y + 1 < h { cell + w } else { usize::from(u16::MAX) };
            let right = if x + 1 < w { cell + 1 } else { usize::from(u16::MAX) };
            moves.extend([up, left, down, right].map(|c| c as u16));
        }
        World { map, agents, rewards, scheme, moves }
    }

    /// Destination of `action` from `cell`, `None` off the grid.
    #[inline]
    pub fn destination(&self, cell: usize, action: usize) -> Option<usize> {
        let to = self.moves[4 * cell + action];
        (to != u16::MAX).then_some(usize::from(to))
    }
}

/// The changing part: cell values, agent positions, targets left.
#[derive(Clone, Debug)]
pub struct EnvState {
    /// 1.0 for a target still to search, 0.2 for clear (what the sensor reads).
    pub values: Vec<f64>,
    /// The cells whose value is a target's, ascending (what the sensor sums).
    targets: Vec<u16>,
    pub positions: Vec<usize>,
    pub remaining: usize,
    /// Time steps taken in this episode.
    pub steps: usize,
    /// Each agent's previous action this episode (`NO_MOVE` at the start).
    last_moves: Vec<u8>,
    /// Scratch: whether agent i searched a target this step.
    searched: Vec<bool>,
}

/// `last_moves` entry before an agent's first move of an episode.
const NO_MOVE: u8 = u8::MAX;

impl EnvState {
    pub fn new(world: &World) -> EnvState {
        EnvState {
            values: vec![CLEAR_VALUE; world.map.cells()],
            targets: Vec::new(),
            positions: vec![0; world.agents],
            remaining: 0,
            steps: 0,
            last_moves: vec![NO_MOVE; world.agents],
            searched: vec![false; world.agents],
        }
    }

    /// Starts an episode from uniformly drawn start cells (independent per
    /// agent); start cells are searched at once, without reward.
    pub fn reset_random(&mut self, world: &World, rng: &mut Rng) {
        let cells = world.map.cells() as u32;
        for p in self.positions.iter_mut() {
            *p = rng.below(cells) as usize;
        }
        self.restart(world);
    }

    /// Starts an episode from the given start cells.
    pub fn reset_at(&mut self, world: &World, starts: &[usize]) {
        self.positions.copy_from_slice(starts);
        self.restart(world);
    }

    fn restart(&mut self, world: &World) {
        let mut remaining = 0;
        for (v, &t) in self.values.iter_mut().zip(world.map.targets()) {
            *v = if t { TARGET_VALUE } else { CLEAR_VALUE };
            remaining += usize::from(t);
        }
        for &p in &self.positions {
            if self.values[p] == TARGET_VALUE {
                self.values[p] = CLEAR_VALUE;
                remaining -= 1;
            }
        }
        self.remaining = remaining;
        list_targets(&self.values, &mut self.targets);
        self.steps = 0;
        self.last_moves.fill(NO_MOVE);
    }

    /// The grid as the sensor reads it.
    #[inline]
    pub fn cells(&self) -> Cells<'_> {
        Cells { values: &self.values, targets: &self.targets }
    }

    pub fn done(&self) -> bool {
        self.remaining == 0
    }

    /// Agent `agent`'s previous action this episode, if it has moved.
    #[inline]
    pub fn last_move(&self, agent: usize) -> Option<usize> {
        let u = self.last_moves[agent];
        (u != NO_MOVE).then_some(usize::from(u))
    }

    /// Moves every agent at once and writes each agent's reward under the
    /// world's scheme into `rewards`. Returns whether the episode ended.
    #[allow(clippy::needless_range_loop)] // several per-agent arrays in step
    pub fn step(&mut self, world: &World, actions: &[usize], rewards: &mut [f64]) -> bool {
        let r = &world.rewards;
        let n = self.positions.len();
        for i in 0..n {
            self.last_moves[i] = actions[i] as u8;
            match world.destination(self.positions[i], actions[i]) {
                Some(to) => {
                    self.positions[i] = to;
                    rewards[i] = r.step;
                }
                None => rewards[i] = r.off_map,
            }
            self.searched[i] = self.values[self.positions[i]] == TARGET_VALUE;
        }
        // Agents on the same newly searched target share its reward.
        let mut searchers = 0usize;
        for i in 0..n {
            if !self.searched[i] {
                continue;
            }
            searchers += 1;
            let cell = self.positions[i];
            let sharing = (0..n).filter(|&j| self.searched[j] && self.positions[j] == cell).count();
            rewards[i] += r.search / sharing as f64;
        }
        for i in 0..n {
            if self.searched[i] {
                let cell = self.positions[i];
                if self.values[cell] == TARGET_VALUE {
                    self.values[cell] = CLEAR_VALUE;
                    if let Ok(at) = self.targets.binary_search(&(cell as u16)) {
                        self.targets.remove(at);
                    }
                    self.remaining -= 1;
                }
            }
        }
        if r.collision != 0.0 {
            for i in 0..n {
                if (0..n).any(|j| j != i && self.positions[j] == self.positions[i]) {
                    rewards[i] += r.collision;
                }
            }
        }
        self.steps += 1;
        let done = self.remaining == 0;
        match world.scheme {
            RewardScheme::Local => {
                if done {
                    // Whoever searched in the final step shares the terminal reward.
                    for i in 0..n {
                        if self.searched[i] {
                            rewards[i] += r.terminal / searchers as f64;
                        }
                    }
                }
            }
            RewardScheme::Combined => {
                if done {
                    rewards[..n].iter_mut().for_each(|x| *x += r.terminal);
                }
            }
            RewardScheme::Difference => {
                for i in 0..n {
                    let cell = self.positions[i];
                    let sole =
                        self.searched[i] && (0..n).all(|j| j == i || !(self.searched[j] && self.positions[j] == cell));
                    // Undo the shared search reward added above, then credit only sole searches.
                    if self.searched[i] {
                        let sharing = (0..n).filter(|&j| self.searched[j] && self.positions[j] == cell).count();
                        rewards[i] -= r.search / sharing as f64;
                    }
                    if sole {
                        rewards[i] += r.search + if done { r.terminal } else { 0.0 };
                    }
                    // Sharing a cell with exactly one other: without i, that
                    // other would not have paid its collision penalty either.
                    if r.collision != 0.0 && (0..n).filter(|&j| self.positions[j] == cell).count() == 2 {
                        rewards[i] += r.collision;
                    }
                }
            }
            RewardScheme::Global => {
                let total: f64 = rewards[..n].iter().sum::<f64>() + if done { r.terminal } else { 0.0 };
                rewards[..n].iter_mut().for_each(|x| *x = total);
            }
        }
        done
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn world(agents: usize, scheme: RewardScheme) -> World {
        let map = Map::parse("##.\n.#.\n...").expect("map");
        World::new(map, agents, Rewards::default(), scheme)
    }

    /// The target list the sensor sums over follows the values through
    /// random episodes of several agents.
    #[test]
    fn the_target_list_follows_the_values() {
        let map = Map::preset("thesis-8x8").expect("preset");
        let w = World::new(map, 3, Rewards::default(), RewardScheme::Global);
        let mut env = EnvState::new(&w);
        let mut rng = Rng::new(9, 0);
        let mut rewards = vec![0.0; 3];
        for _ in 0..20 {
            env.reset_random(&w, &mut rng);
            while !env.done() {
                assert_eq!(env.cells().targets, crate::engine::sensor::targets_of(&env.values).as_slice());
                let actions: Vec<usize> = (0..3).map(|_| rng.below(4) as usize).collect();
                env.step(&w, &actions, &mut rewards);
            }
            assert!(env.cells().targets.is_empty());
        }
    }

    #[test]
    fn single_agent_rewards() {
        let w = world(1, RewardScheme::Local);
        let mut s = EnvState::new(&w);
        s.reset_at(&w, &[0]);
        assert_eq!(s.remaining, 2);
        let mut r = [0.0];
        assert!(!s.step(&w, &[0], &mut r)); // up: off the grid
        assert_eq!(r[0], -1.0);
        assert!(!s.step(&w, &[3], &mut r)); // right onto a target
        assert!((r[0] - 0.7).abs() < 1e-12);
        assert!(s.step(&w, &[2], &mut r)); // down onto the last target
        assert!((r[0] - 5.7).abs() < 1e-12);
        assert_eq!(s.steps, 3);
    }

    #[test]
    fn shared_target_and_schemes() {
        // Agents at cells 0 and 2 both step onto cell 1, the last target.
        for (scheme, expected) in [
            (RewardScheme::Local, [0.3 + 2.5, 0.3 + 2.5]),
            (RewardScheme::Combined, [0.3 + 5.0, 0.3 + 5.0]),
            (RewardScheme::Global, [0.6 + 5.0, 0.6 + 5.0]),
        ] {
            let map = Map::parse("##.\n...\n...").expect("map");
            let w = World::new(map, 2, Rewards::default(), scheme);
            let mut s = EnvState::new(&w);
            s.reset_at(&w, &[0, 2]);
            assert_eq!(s.remaining, 1);
            let mut r = [0.0; 2];
            assert!(s.step(&w, &[3, 1], &mut r));
            for (g, e) in r.iter().zip(expected) {
                assert!((g - e).abs() < 1e-12, "{scheme:?}: {r:?}");
            }
        }
    }

    /// D_i = G(all moves) - G(all but agent i's), by brute force: the
    /// global reward of the step once with every agent and once with agent i
    /// left out (its start cell stays searched, as it was before the step).
    #[test]
    fn difference_rewards_are_the_team_reward_minus_the_counterfactual() {
        let rewards = Rewards { collision: -0.5, ..Rewards::default() };
        let team = |map: &Map, starts: &[usize], actions: &[usize], skip: Option<usize>| -> f64 {
            let full = World::new(map.clone(), starts.len(), rewards, RewardScheme::Global);
            let mut before = EnvState::new(&full);
            before.reset_at(&full, starts);
            let keep: Vec<usize> = (0..starts.len()).filter(|&i| Some(i) != skip).collect();
            let w = World::new(map.clone(), keep.len(), rewards, RewardScheme::Global);
            let mut s = EnvState::new(&w);
            s.reset_at(&w, &keep.iter().map(|&i| starts[i]).collect::<Vec<_>>());
            s.values.clone_from(&before.values);
            s.targets.clone_from(&before.targets);
            s.remaining = before.remaining;
            let mut r = vec![0.0; keep.len()];
            s.step(&w, &keep.iter().map(|&i| actions[i]).collect::<Vec<_>>(), &mut r);
            r[0]
        };
        for (rows, starts, actions) in [
            ("##.\n.#.\n..#", [3usize, 5], [3usize, 1]), // both onto target 4: a shared search
            ("##.\n.#.\n..#", [2, 7], [2, 3]),           // agent 1 alone searches 8
            ("##.\n.#.\n..#", [0, 8], [3, 0]),           // agent 0 alone searches 1
            ("#..\n...\n..#", [1, 7], [1, 3]),           // each searches one of the last two: the end
            ("#..\n...\n...", [1, 3], [1, 0]),           // both onto the last target: the end, shared
            ("#..\n...\n...", [2, 6], [0, 3]),           // agent 0 off the grid
        ] {
            let map = Map::parse(rows).expect("map");
            let w = World::new(map.clone(), 2, rewards, RewardScheme::Difference);
            let mut s = EnvState::new(&w);
            s.reset_at(&w, &starts);
            let mut r = [0.0; 2];
            s.step(&w, &actions, &mut r);
            let g = team(&map, &starts, &actions, None);
            for (i, got) in r.iter().enumerate() {
                let expected = g - team(&map, &starts, &actions, Some(i));
                assert!((got - expected).abs() < 1e-12, "{rows:?} agent {i}: {got} vs {expected}");
            }
        }
    }

    #[test]
    fn collisions_cost_both_agents_when_asked() {
        let map = Map::parse("...\n...\n..#").expect("map");
        let rewards = Rewards { collision: -0.5, ..Rewards::default() };
        let w = World::new(map, 2, rewards, RewardScheme::Local);
        let mut s = EnvState::new(&w);
        s.reset_at(&w, &[0, 2]);
        let mut r = [0.0; 2];
        s.step(&w, &[3, 1], &mut r); // both onto cell 1
        assert_eq!(r, [-0.6, -0.6]);
        s.step(&w, &[1, 3], &mut r); // apart again
        assert_eq!(r, [-0.1, -0.1]);
    }

    /// Each agent remembers its own last action, a move off the grid
    /// included, until the next episode starts.
    #[test]
    fn last_moves_follow_each_agent_and_reset_with_the_episode() {
        let w = world(2, RewardScheme::Local);
        let mut s = EnvState::new(&w);
        s.reset_at(&w, &[6, 8]);
        assert_eq!((s.last_move(0), s.last_move(1)), (None, None));
        let mut r = [0.0; 2];
        s.step(&w, &[1, 0], &mut r); // agent 0 off the grid, agent 1 up
        assert_eq!((s.last_move(0), s.last_move(1)), (Some(1), Some(0)));
        s.step(&w, &[3, 2], &mut r);
        assert_eq!((s.last_move(0), s.last_move(1)), (Some(3), Some(2)));
        s.reset_random(&w, &mut Rng::new(1, 0));
        assert_eq!((s.last_move(0), s.last_move(1)), (None, None));
    }

    #[test]
    fn global_sums_moves_of_both() {
        let w = world(2, RewardScheme::Global);
        let mut s = EnvState::new(&w);
        s.reset_at(&w, &[8, 6]);
        let mut r = [0.0; 2];
        s.step(&w, &[3, 1], &mut r); // both off the grid
        assert_eq!(r, [-2.0, -2.0]);
    }
}
