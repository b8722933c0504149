//! Studies run by `sweep reproduce`: [`reproduce`] the thesis's own tables
//! with its settings, beside its numbers; [`beyond`] the settings sweep
//! recommends, beside the thesis's best rows, and one policy for several
//! team sizes; [`unseen`] policies trained on generated maps, on maps they
//! never saw; [`fields`] one policy per bigger field with several team
//! sizes, against the lawnmower and the greedy oracle.

pub mod beyond;
pub mod fields;
pub mod reproduce;
pub mod unseen;
