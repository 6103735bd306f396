format: jb-book
root: book/intro
chapters:
  - file: book/workshop
  - file: notebooks/00_sample_subject_in_3d
  - file: notebooks/01_data_processing
  - file: notebooks/02_joint_model_personalization
  - file: notebooks/03_muscle_tendon_personalization
  - file: notebooks/04_ground_contact_personalization
  - file: notebooks/05_neural_control_personalization
  - file: notebooks/06_tracking_optimization
  - file: notebooks/07_design_optimization
  - file: notebooks/08_metabolic_cost
  - file: notebooks/08a_compliant_tendons_and_minimum_energy
  - file: notebooks/09_pelvic_sarcoma_study
  - file: notebooks/10_grand_challenge
  - file: notebooks/speed
  - file: book/references
