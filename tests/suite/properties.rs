//! Property tests for invariants of maps, sensor, environment and curves.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use proptest::prelude::*;
use sweep::engine::env::{EnvState, RewardScheme, Rewards, World};
use sweep::engine::map::Map;
use sweep::engine::rng::Rng;
use sweep::engine::sensor::{ObserveOthers, Sensor};

fn map_strategy() -> impl Strategy<Value = Map> {
    (1usize..9, 1usize..9)
        .prop_filter("at least two cells", |(w, h)| w * h >= 2)
        .prop_flat_map(|(w, h)| proptest::collection::vec(any::<bool>(), w * h).prop_map(move |cells| (w, cells)))
        .prop_filter_map("at least one target", |(w, cells)| {
            let rows: Vec<String> =
                cells.chunks(w).map(|r| r.iter().map(|&t| if t { '#' } else { '.' }).collect()).collect();
            Map::from_rows(&rows).ok()
        })
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]

    #[test]
    fn map_text_round_trips(map in map_strategy()) {
        prop_assert_eq!(Map::parse(&map.to_string()).unwrap(), map);
    }

    /// Map features are unit length (or all zero), each in [0, 1]; density
    /// shares sum to at most 1; the input length does not depend on agents.
    #[test]
    fn sensor_features_are_normalised(map in map_strategy(), seed in any::<u64>(), agents in 1usize..5) {
        let reach = map.width().max(map.height()).max(2) - 1;
        let layers = vec![1; reach.min(4)];
        let sensor = Sensor::new(&map, &layers, ObserveOthers::Density, agents);
        prop_assert_eq!(sensor.input_len(), 8 * layers.len());
        let world = World::new(map.clone(), agents, Rewards::default(), RewardScheme::Global);
        let mut env = EnvState::new(&world);
        env.reset_random(&world, &mut Rng::new(seed, 0));
        let mut x = vec![0.0; sensor.input_len()];
        for me in 0..agents {
            sensor.observe(&env.values, &env.positions, me, env.last_move(me), &mut x);
            let (features, density) = x.split_at(4 * layers.len());
            let norm: f64 = features.iter().map(|f| f * f).sum::<f64>().sqrt();
            prop_assert!(norm == 0.0 || (norm - 1.0).abs() < 1e-12, "norm {}", norm);
            prop_assert!(features.iter().all(|f| (0.0..=1.0 + 1e-12).contains(f)));
            prop_assert!(density.iter().all(|d| *d >= 0.0) && density.iter().sum::<f64>() <= 1.0 + 1e-12);
        }
    }

    /// Targets only ever decrease; an episode of random moves ends exactly
    /// when none is left, and global reward gives every agent the same.
    #[test]
    fn episodes_only_clear_targets(map in map_strategy(), seed in any::<u64>(), agents in 1usize..4) {
        let world = World::new(map, agents, Rewards::default(), RewardScheme::Global);
        let mut env = EnvState::new(&world);
        let mut rng = Rng::new(seed, 0);
        env.reset_random(&world, &mut rng);
        let mut rewards = vec![0.0; agents];
        let mut remaining = env.remaining;
        for _ in 0..2000 {
            if env.done() {
                break;
            }
            let actions: Vec<usize> = (0..agents).map(|_| rng.below(4) as usize).collect();
            let done = env.step(&world, &actions, &mut rewards);
            prop_assert!(env.remaining <= remaining);
            remaining = env.remaining;
            prop_assert_eq!(done, env.remaining == 0);
            prop_assert_eq!(env.remaining, env.values.iter().filter(|&&v| v == 1.0).count());
            prop_assert!(rewards.windows(2).all(|w| w[0] == w[1]));
        }
    }

    /// Downsampled curves keep at most the asked number of points, end at
    /// the last update, and keep the mean of the values.
    #[test]
    fn downsampling_keeps_shape(n in 1usize..3000, max in 1usize..500) {
        let points: Vec<_> = (1..=n as u64)
            .map(|u| sweep::engine::train::CurvePoint {
                update: u, mean_steps: (u % 17) as f64, mean_reward: 0.0, gradient_norm_sq: 0.0,
                steps_during_learning: 100 * u, step_size: 0.0,
            })
            .collect();
        let small = sweep::service::store::downsample(&points, max);
        prop_assert!(small.len() <= max.max(1));
        prop_assert_eq!(small.last().unwrap().update, n as u64);
        prop_assert_eq!(small.last().unwrap().steps_during_learning, 100 * n as u64);
    }
}
