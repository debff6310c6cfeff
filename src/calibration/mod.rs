//! Calibration of the kinematic model from measured tip positions (an electromagnetic tracker,
//! a stereo camera): the measurement file ([`measurements`]), the parameters a fit may change
//! ([`params`]), the model's tip per row along the robot's own joint path ([`predict`]), the
//! Levenberg-Marquardt fit with uncertainties and cross-validation ([`fit`]), the calibrated
//! configuration written in the original's layout ([`write`]), and synthetic measurements of a
//! known perturbed model for tests and examples ([`synthetic`]).
//!
//! Runs off the control loop: it allocates freely.

pub mod fit;
mod lm;
pub mod measurements;
pub mod params;
pub mod predict;
pub mod synthetic;
pub mod write;

pub use fit::{
    calibrate, CalibrationOptions, CalibrationReport, FittedParameter, TipErrors, TrackerPose,
};
pub use measurements::{Frame, Measurement, MeasurementError, Measurements};
pub use params::{parse_fit_list, Candidate, ModelParameter, DEFAULT_FIT};

/// Why a calibration could not be done.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum CalibrationError {
    #[error(transparent)]
    Measurements(#[from] MeasurementError),
    #[error("the configured model is not usable: {0}")]
    Model(String),
    #[error("{0}")]
    Options(String),
    #[error("the model cannot predict the measurements: {0}")]
    Predict(predict::PredictError),
    #[error("the fit failed: {0}")]
    Fit(String),
    #[error("cannot write the calibrated configuration: {0}")]
    Write(String),
}
