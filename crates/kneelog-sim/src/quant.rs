//! Output resolution of the simulated sensors: every raw channel leaves the simulator as a
//! value the hardware could have delivered (an ADC code times its step, or a float32), so
//! sessions carry no digits a sensor does not have and compress like real recordings.

/// Bits of the IMUs' accelerometer and gyroscope converters (MEMS IMUs of the Xsens
/// MTi-1 / InvenSense class deliver 16-bit two's-complement samples over the full scale).
pub const IMU_ADC_BITS: u32 = 16;

/// Bits of the goniometer's resistance converter (the 12-bit SAR ADC of a small wireless
/// acquisition unit's microcontroller).
pub const GONIO_ADC_BITS: u32 = 12;

/// Full scale of the goniometer's resistance-difference converter, +- ohm: twice the
/// largest reading the subject model can produce (~250 ohm: 1.6 ohm/deg bench sensitivity,
/// +10 % on the body, +10 % drift, 110 deg of running swing, 25 ohm offset), so it clips
/// nothing in any protocol. With 12 bits the step is 0.25 ohm, 0.16-0.31 deg.
pub const GONIO_RANGE_OHM: f64 = 512.0;

/// A signed `bits`-bit converter spanning `[-range, range)`: the step is `2 range / 2^bits`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Adc {
    step: f64,
    min_code: f64,
    max_code: f64,
}

impl Adc {
    /// A converter of `bits` bits over +-`range` (physical units).
    pub fn new(bits: u32, range: f64) -> Self {
        let half = f64::from(1u32 << (bits - 1));
        Self {
            step: range / half,
            min_code: -half,
            max_code: half - 1.0,
        }
    }

    /// The converter's step (one least significant bit), physical units.
    pub fn step(&self) -> f64 {
        self.step
    }

    /// `v` as the converter reports it: the nearest code (ties away from zero), saturated
    /// at the end codes, times the step. NaN reads as code 0.
    pub fn quantise(&self, v: f64) -> f64 {
        let code = (v / self.step).round();
        let code = if code.is_nan() {
            0.0
        } else {
            code.clamp(self.min_code, self.max_code)
        };
        code * self.step
    }
}

/// The goniometer's converter.
pub fn gonio_adc() -> Adc {
    Adc::new(GONIO_ADC_BITS, GONIO_RANGE_OHM)
}

/// A unit quaternion component as a float32 output delivers it (the reference IMUs'
/// orientation output is single precision).
pub fn to_f32(v: f64) -> f64 {
    f64::from(v as f32)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn adc_rounds_to_the_step_and_saturates() {
        let a = Adc::new(16, 16.0 * 9.81);
        assert_eq!(a.step(), 9.81 / 2048.0);
        assert_eq!(a.quantise(0.0), 0.0);
        assert_eq!(a.quantise(a.step() * 0.49), 0.0);
        assert_eq!(a.quantise(a.step() * 0.51), a.step());
        assert_eq!(a.quantise(-a.step() * 3.2), -3.0 * a.step());
        assert_eq!(a.quantise(1e9), 32767.0 * a.step());
        assert_eq!(a.quantise(-1e9), -32768.0 * a.step());
        assert_eq!(a.quantise(f64::NAN), 0.0);
        let g = gonio_adc();
        assert_eq!(g.step(), 0.25);
        assert_eq!(g.quantise(10.12), 10.0);
        assert_eq!(g.quantise(10.13), 10.25);
        assert_eq!(g.quantise(-600.0), -512.0);
    }

    #[test]
    fn float32_output_keeps_single_precision() {
        let v = 0.123_456_789_012_345_f64;
        let q = to_f32(v);
        assert_ne!(q, v);
        assert!((q - v).abs() < 1e-8);
        assert_eq!(q.to_bits() & ((1u64 << 29) - 1), 0);
    }
}
