"""``python -m sb3_crr.zoo train | enjoy | record_video | plot_train | plot_from_file | all_plots [rl-zoo flags]``."""

from sb3_crr.zoo.main import main

if __name__ == "__main__":
    main()
