//! The typed stream tables every recording becomes, whatever it came from (a raw xSlider session
//! or a third-party CSV): SI units, device time in ns, one Parquet file per stream.
//!
//! | stream | columns |
//! |---|---|
//! | `imu1`, `imu2` | `t_ns`, `recv_ns` (int64), `acc_x/y/z` m/s^2, `gyr_x/y/z` rad/s, `mag_x/y/z` uT (null without a magnetometer) |
//! | `fusion1`, `fusion2` | `t_ns`, `recv_ns`, `heading_rad`, `lin_acc_x/y/z`, `gravity_x/y/z` m/s^2 (null where the source has only a heading) |
//! | `slam` | `t_ns`, `recv_ns`, `x_m`, `y_m`, `heading_rad` (the SLAM anchor's pose) |

use std::path::Path;
use std::sync::Arc;

use arrow_array::RecordBatch;
use arrow_array::{ArrayRef, Int64Array};
use arrow_schema::{DataType, Field, Schema};

use crate::table::{int64_column, nan_as_null, numeric_column, read_table, write_table};
use crate::StagesError;

/// A stream in memory: time columns and named float channels (NaN = null).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Stream {
    pub t_ns: Vec<i64>,
    pub recv_ns: Vec<i64>,
    pub names: Vec<&'static str>,
    pub channels: Vec<Vec<f64>>,
}

pub const IMU_CHANNELS: [&str; 9] = [
    "acc_x", "acc_y", "acc_z", "gyr_x", "gyr_y", "gyr_z", "mag_x", "mag_y", "mag_z",
];
pub const FUSION_CHANNELS: [&str; 7] = [
    "heading_rad",
    "lin_acc_x",
    "lin_acc_y",
    "lin_acc_z",
    "gravity_x",
    "gravity_y",
    "gravity_z",
];
pub const SLAM_CHANNELS: [&str; 3] = ["x_m", "y_m", "heading_rad"];

impl Stream {
    pub fn new(names: &[&'static str]) -> Stream {
        Stream {
            t_ns: Vec::new(),
            recv_ns: Vec::new(),
            names: names.to_vec(),
            channels: vec![Vec::new(); names.len()],
        }
    }
    pub fn len(&self) -> usize {
        self.t_ns.len()
    }
    pub fn is_empty(&self) -> bool {
        self.t_ns.is_empty()
    }
    pub fn push(&mut self, t_ns: i64, recv_ns: i64, values: &[f64]) {
        debug_assert_eq!(values.len(), self.channels.len());
        self.t_ns.push(t_ns);
        self.recv_ns.push(recv_ns);
        for (channel, v) in self.channels.iter_mut().zip(values) {
            channel.push(*v);
        }
    }
    pub fn channel(&self, name: &str) -> Option<&[f64]> {
        self.names
            .iter()
            .position(|n| *n == name)
            .map(|i| self.channels[i].as_slice())
    }
    /// Reorders samples by device time (stable: equal stamps keep their arrival order). Sessions
    /// arrive nearly sorted, so the columns are only gathered when some sample is out of place.
    pub fn sort_by_time(&mut self) {
        if self.t_ns.windows(2).all(|w| w[0] <= w[1]) {
            return;
        }
        let mut order: Vec<usize> = (0..self.len()).collect();
        order.sort_by_key(|&i| self.t_ns[i]);
        let gather_i64 = |v: &[i64]| order.iter().map(|&i| v[i]).collect::<Vec<_>>();
        self.t_ns = gather_i64(&self.t_ns);
        self.recv_ns = gather_i64(&self.recv_ns);
        for channel in &mut self.channels {
            *channel = order.iter().map(|&i| channel[i]).collect();
        }
    }
    /// Keeps the samples where `keep` is true.
    pub fn retain(&mut self, keep: &[bool]) {
        if keep.iter().all(|k| *k) {
            return;
        }
        fn filter<T: Copy>(v: &mut Vec<T>, keep: &[bool]) {
            let mut flags = keep.iter();
            v.retain(|_| *flags.next().expect("one flag per sample"));
        }
        filter(&mut self.t_ns, keep);
        filter(&mut self.recv_ns, keep);
        for channel in &mut self.channels {
            filter(channel, keep);
        }
    }

    pub fn to_batch(&self) -> Result<RecordBatch, StagesError> {
        self.clone().into_batch()
    }

    /// The table, taking the columns over instead of copying them.
    pub fn into_batch(self) -> Result<RecordBatch, StagesError> {
        let mut fields = vec![
            Field::new("t_ns", DataType::Int64, false),
            Field::new("recv_ns", DataType::Int64, false),
        ];
        let mut columns: Vec<ArrayRef> = vec![
            Arc::new(Int64Array::from(self.t_ns)),
            Arc::new(Int64Array::from(self.recv_ns)),
        ];
        for (name, values) in self.names.iter().zip(self.channels) {
            fields.push(Field::new(*name, DataType::Float64, true));
            columns.push(nan_as_null(values));
        }
        Ok(RecordBatch::try_new(
            Arc::new(Schema::new(fields)),
            columns,
        )?)
    }

    pub fn write(&self, path: &Path) -> Result<(), StagesError> {
        write_table(path, &self.to_batch()?)
    }

    pub fn read(path: &Path, names: &[&'static str]) -> Result<Stream, StagesError> {
        let batch = read_table(path)?;
        // Errors name the stream's file: these tables are our own artifacts.
        let in_file = |e: StagesError| match e {
            StagesError::BadColumn { column, message } => StagesError::BadFile {
                path: path.to_path_buf(),
                message: format!("column `{column}`: {message}"),
            },
            other => other,
        };
        let mut stream = Stream::new(names);
        stream.t_ns = int64_column(&batch, "t_ns").map_err(in_file)?;
        stream.recv_ns = int64_column(&batch, "recv_ns").map_err(in_file)?;
        for (i, name) in names.iter().enumerate() {
            stream.channels[i] = numeric_column(&batch, name).map_err(in_file)?;
        }
        Ok(stream)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn streams_round_trip_through_parquet_with_nulls() {
        let dir = tempfile::tempdir().unwrap();
        let mut stream = Stream::new(&IMU_CHANNELS);
        stream.push(
            10,
            12,
            &[
                0.1,
                0.2,
                9.8,
                0.01,
                -0.02,
                0.5,
                f64::NAN,
                f64::NAN,
                f64::NAN,
            ],
        );
        stream.push(24, 30, &[0.0, -0.1, 9.81, 0.0, 0.0, -0.5, 20.0, 1.0, -40.0]);
        let path = dir.path().join("imu.parquet");
        stream.write(&path).unwrap();
        let back = Stream::read(&path, &IMU_CHANNELS).unwrap();
        assert_eq!(back.t_ns, stream.t_ns);
        assert_eq!(back.recv_ns, stream.recv_ns);
        for (a, b) in back.channels.iter().zip(&stream.channels) {
            for (x, y) in a.iter().zip(b) {
                assert!(x == y || (x.is_nan() && y.is_nan()));
            }
        }
    }
}
